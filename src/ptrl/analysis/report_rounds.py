"""The report's "Query rounds" section: held-out accuracy against labels, round by round.

A run with `[queries] rounds > 1` (docs/pipeline.md, "Query rounds") trains the selector's models
after every round; the `teacher` stage keeps each round's label count, selection scores and the
models' held-out accuracy. This section draws that curve (one line per ensemble member, its last
point the chain model of the same seed trained on every label) and tabulates the rounds, so a
reader sees whether the later rounds' labels paid off.
"""
from __future__ import annotations

import html
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ptrl.analysis import plots
from ptrl.analysis.page import Section, img
from ptrl.analysis.report_segments import ChainRecords
from ptrl.layout import RunLayout

__all__ = ["rounds_section"]


def rounds_section(run_dir: Path, runs: Sequence[ChainRecords], config: Mapping[str, Any]) -> Section | None:
    """None for a run of one uniform draw (no rounds to show)."""
    layout = RunLayout(run_dir)
    history = ((layout.done("teacher") or {}).get("info") or {}).get("rounds")
    if not history:
        return None
    scored = [h for h in history if h.get("models")]
    selector = scored[0]["models"]["stages"][0].split("/")[3] if scored else None
    final = {r.seed: r.reward["info"].get("heldout_accuracy") for r in runs if r.method == selector and r.reward}
    series = _member_series(scored, history[-1]["labelled"], final)
    sampler = config.get("queries", {}).get("sampler", "?")
    parts = []
    if series:
        parts.append(img(plots.plot_learning_curves(
            {f"{selector}, sampler {sampler}": series}, xlabel="labels (rounds 1..r)",
            ylabel="held-out accuracy (non-tie labels)", title="held-out accuracy after each round",
            width=560, height=340), "held-out accuracy after each round"))
    rows = "".join(_row(layout, h, final if h is history[-1] else None) for h in history)
    table = ("<table class='results'><tr><th>round</th><th>labels so far</th><th>this round: first / second / "
             "equal</th><th>mean score: chosen / pool</th><th>held-out accuracy (mean of models)</th></tr>"
             f"{rows}</table>")
    note = (f"<p class='note'>Round 1 is uniform; each later round keeps the pairs of a uniform pool that "
            f"sampler {html.escape(str(sampler))} scores highest with the previous round's {selector} models. "
            "The last round's accuracy is the chains' models, trained on every label.</p>")
    return Section("Query rounds", "<div class='row'>" + "".join(parts) + table + "</div>" + note, "rounds")


def _member_series(scored: Sequence[Mapping[str, Any]], total: int,
                   final: Mapping[int, float | None]) -> list[tuple[np.ndarray, np.ndarray]]:
    """One (labels, accuracy) curve per member seed; a seed's chain model adds the last point."""
    out = []
    members = len(scored[0]["models"]["stages"]) if scored else 0
    for k in range(max(members, len(final))):
        xs = [h["labelled"] for h in scored if k < len(h["models"]["heldout_accuracy"])]
        ys = [h["models"]["heldout_accuracy"][k] for h in scored if k < len(h["models"]["heldout_accuracy"])]
        if final.get(k) is not None and np.isfinite(final[k]):
            xs, ys = xs + [total], ys + [final[k]]
        if xs:
            out.append((np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)))
    return out


def _row(layout: RunLayout, h: Mapping[str, Any], final: Mapping[int, float | None] | None) -> str:
    done = layout.done(f"rounds/{h['round']}/teacher") or {}
    c = (done.get("info") or {}).get("this_round") or (done.get("info") or {}).get("train") or {}
    split = f"{c.get('first', '–')} / {c.get('second', '–')} / {c.get('equal', '–')}"
    sel = h.get("selection") or {}
    score = "uniform" if not sel else f"{_f(sel.get('score_mean_selected'))} / {_f(sel.get('score_mean_pool'))}"
    if final is not None:
        accs = [a for a in final.values() if a is not None and np.isfinite(a)]
        acc = _f(np.mean(accs)) if accs else "–"
    else:
        acc = _f((h.get("models") or {}).get("heldout_accuracy_mean"))
    return f"<tr><td>{h['round']}</td><td>{h['labelled']}</td><td>{split}</td><td>{score}</td><td>{acc}</td></tr>"


def _f(x: Any) -> str:
    return "–" if x is None else f"{float(x):.3f}"
