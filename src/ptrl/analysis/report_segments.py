"""The report's sections on held-out segments: agreement of teacher, oracle and models, and for
chosen segments the learned reward r̂_t with PT's importance weight w_t (the paper's Figure 3) and
the segment's video, whose coloured rim follows w_t (appendix E)."""
from __future__ import annotations

import base64
import dataclasses
import html
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ptrl.analysis import plots
from ptrl.analysis.page import Section, img
from ptrl.analysis.segments import score_segments
from ptrl.analysis.tables import METHOD_LABELS
from ptrl.checkpoint import load_reward_model
from ptrl.data.preferences import PreferenceSet
from ptrl.data.queries import QuerySet, segment_returns
from ptrl.errors import PtrlError
from ptrl.layout import RunLayout
from ptrl.teachers import make_teacher

LEARNED = ("pt", "mr", "nmr")


@dataclasses.dataclass
class ChainRecords:
    """The done.json records of one (method, seed) chain (None: that stage has not finished)."""

    method: str
    seed: int
    reward: dict[str, Any] | None
    relabel: dict[str, Any] | None
    iql: dict[str, Any] | None
    evaluate: dict[str, Any] | None


def models_on_segments(run_dir: Path, manifest: Mapping[str, Any], runs: Sequence[ChainRecords], segments: int,
                        video: bool, video_size: int, log: Callable[[str], None]) -> list[Section]:
    """Teacher agreement and Figure 3; both need the dataset and the trained models."""
    first = {}
    for r in runs:
        if r.method in LEARNED and r.reward and r.method not in first:
            first[r.method] = r
    held_path = RunLayout(run_dir).labels("heldout")
    if not first or not held_path.exists():
        return [Section("Reward and importance weight along segments (Figure 3)",
                        "<p class='note'>Needs a trained reward model and held-out queries.</p>", "figure3")]
    try:
        dataset = RunLayout(run_dir).dataset_ref(manifest).load()
    except Exception as exc:  # the report must still be written when the data moved
        return [Section("Reward and importance weight along segments (Figure 3)",
                        f"<p class='note'>Cannot load the run's dataset: {html.escape(str(exc))}</p>", "figure3")]
    held = PreferenceSet.load(held_path, dataset=dataset)

    models, failed = {}, []
    for m, r in first.items():
        try:
            models[m] = load_reward_model(run_dir / r.reward["info"]["checkpoint"])
        except PtrlError as exc:  # e.g. a checkpoint from an older ptrl: say so, keep the rest of the page
            failed.append(f"<p class='note'>Cannot load the {html.escape(METHOD_LABELS.get(m, m))} checkpoint: "
                          f"{html.escape(str(exc))}</p>")
    fig3 = (_figure3(dataset, held, models, first, manifest, segments, video, video_size, log) if models else
            Section("Reward and importance weight along segments (Figure 3)", "", "figure3"))
    fig3.body = "".join(failed) + fig3.body
    return [_agreement(run_dir, dataset, held, first, manifest), fig3]


def _agreement(run_dir: Path, dataset: Any, held: Any, first: Mapping[str, ChainRecords],
               manifest: Mapping[str, Any]) -> Section:
    """How often the teacher, the oracle and each model pick the same segment of a held-out query."""
    labels: dict[str, np.ndarray] = {"teacher": np.asarray(held.labels, dtype=np.float64)}
    if held.teacher.split(":")[0] != "oracle":
        try:
            oracle = make_teacher("oracle").label(dataset, QuerySet(held.starts_0, held.starts_1, held.segment_length,
                                                                    dataset.fingerprint), np.random.default_rng(0))
            labels["oracle"] = np.asarray(oracle.labels, dtype=np.float64)
        except Exception:  # an oracle that needs information this dataset lacks: leave it out
            pass
    for method, r in first.items():
        scores = RunLayout(run_dir).heldout_scores(method, r.seed)
        if scores.exists():
            with np.load(scores) as z:
                d = z["score_1"] - z["score_0"]
            labels[f"{METHOD_LABELS.get(method, method)} s{r.seed}"] = np.where(d > 0, 1.0, np.where(d < 0, 0.0, 0.5))
    m = plots.teacher_agreement(labels)
    body = img(plots.plot_agreement(m, list(labels), title="agreement on held-out queries",
                                     width=560, height=460), "teacher agreement")
    body += (f"<p class='note'>teacher = {html.escape(held.teacher)}; oracle = the official scripted teacher "
             "(the segment with the higher task return); PT s0 = PT trained with seed 0. "
             "Fraction of held-out queries on which two judges prefer the same segment "
             "(skipped queries left out; a model's judgement is the sign of its score difference, so ties by "
             "the teacher never count as agreement with a model).</p>")
    return Section("Agreement between teacher, oracle and models", body, "agreement")


def _figure3(dataset: Any, held: Any, models: Mapping[str, Any], first: Mapping[str, ChainRecords],
             manifest: Mapping[str, Any], segments: int, video: bool, video_size: int,
             log: Callable[[str], None]) -> Section:
    H = held.segment_length
    starts = np.unique(np.concatenate([held.starts_0, held.starts_1]))
    returns = segment_returns(dataset, starts, H)
    order = np.argsort(returns)
    k = min(segments, starts.size // 2 if starts.size > 1 else 1)
    chosen = [("highest", i) for i in order[::-1][:k]] + [("lowest", i) for i in order[:k]]
    task = manifest.get("config", {}).get("task", "")
    parts = [("<p class='note'>Held-out segments with the highest and the lowest task return. For each learned "
              "model (its first seed): r̂_t, and for PT the importance weight w_t of the preference attention "
              "(the paper's Figure 3); the dashed line is the task reward. "
              + ("The video's rim brightness follows PT's w_t (appendix E)." if "pt" in models else "")
              + "</p>")]
    note_done = False
    for which, i in chosen:
        start = int(starts[i])
        seg_title = f"{which} return: rows {start}–{start + H - 1}, task return {returns[i]:.1f}"
        figs = []
        w_pt = None
        for method, model in models.items():
            out = score_segments(model, dataset, np.array([start]), H)
            w = None if out.weights is None else out.weights[0]
            if method == "pt":
                w_pt = w
            figs.append(img(plots.plot_reward_and_weight(
                out.rewards[0], w, true_rewards=dataset.rewards[start:start + H],
                title=f"{METHOD_LABELS.get(method, method)} (seed {first[method].seed})", width=400,
                height=380 if w is not None else 260), f"{method} reward"))
        media = ""
        if video:
            if not dataset.has_state:
                if not note_done:
                    media = ("<p class='note'>No video: this dataset stores no MuJoCo state (qpos/qvel), so its "
                             "segments cannot be rendered.</p>")
                    note_done = True
            else:
                log(f"report: rendering segment at row {start}")
                media = _video(task, dataset, start, H, w_pt, video_size)
        parts.append(f"<div class='segment'><h3>{html.escape(seg_title)}</h3><div class='row'>{''.join(figs)}"
                     f"{media}</div></div>")
    return Section("Reward and importance weight along segments (Figure 3)", "".join(parts), "figure3")


def _video(task: str, dataset: Any, start: int, length: int, weights: np.ndarray | None, size: int) -> str:
    """An embedded MP4 of the segment, or a note saying why there is none."""
    try:
        from ptrl.envs.render import render_segment, write_mp4

        frames = render_segment(task, dataset, start, length, width=size, height=size, rim_weights=weights)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "segment.mp4"
            write_mp4(frames, path, fps=30)
            data = base64.b64encode(path.read_bytes()).decode()
    except Exception as exc:  # no OpenGL, no renderer module: the report still stands
        return f"<p class='note'>No video: rendering failed ({html.escape(type(exc).__name__)}: " \
               f"{html.escape(str(exc)[:200])}).</p>"
    caption = "rim brightness = PT's w_t" if weights is not None else "segment video"
    return (f"<figure><video controls loop muted autoplay playsinline width='{size}' height='{size}' "
            f"src='data:video/mp4;base64,{data}'></video><figcaption>{caption}</figcaption></figure>")
