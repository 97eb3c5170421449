"""Sanity checks on a run's results that the report shows next to the numbers."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

#: an evaluation whose episodes are shorter than this share of the reference length is flagged
SHORT_EPISODE_SHARE = 0.5


def episode_length_checks(runs: Sequence[Any], dataset_length: float | None) -> dict[tuple[str, int], tuple[bool, str]]:
    """Per evaluated run: (ok, explanation) from its mean episode length against a reference.

    The reference is the task-reward agent's mean length (same data, same IQL) when the run has one,
    else the dataset's mean episode length. Much shorter episodes mean the agent falls early, the
    failure a badly offset learned reward produces on tasks that end when the agent falls.
    """
    ref_runs = [r.evaluate["info"].get("length_mean") for r in runs
                if r.method == "task-reward" and r.evaluate and r.evaluate["info"].get("length_mean")]
    if ref_runs:
        ref, what = float(sum(ref_runs) / len(ref_runs)), "the task-reward agent's"
    elif dataset_length:
        ref, what = float(dataset_length), "the dataset's mean episode"
    else:
        ref, what = None, ""
    out = {}
    for r in runs:
        if not r.evaluate:
            continue
        length = r.evaluate["info"].get("length_mean")
        if length is None or ref is None:
            out[(r.method, r.seed)] = (True, "no reference length")
        elif length < SHORT_EPISODE_SHARE * ref:
            out[(r.method, r.seed)] = (False, f"falls early: {length:.0f} steps vs {ref:.0f} ({what} length)")
        else:
            out[(r.method, r.seed)] = (True, f"ok: {length:.0f} steps vs {ref:.0f} ({what} length)")
    return out


_MODEL_NAMES = {"pt": "Preference Transformer (causal transformer + preference attention, non-Markovian)",
                "mr": "MR (an MLP on one transition: a Markovian reward)",
                "nmr": "NMR (an LSTM over the segment: non-Markovian, no attention)"}


def method_notes(runs: Sequence[Any], config: dict[str, Any]) -> list[tuple[str, str]]:
    """(method, one sentence saying what its results column is) for each method of the run."""
    teacher = (config.get("teacher") or {}).get("spec") or "the given preferences"
    queries = config.get("queries") or {}
    relabel = config.get("relabel") or {}
    norm = relabel.get("normalize", "official")
    if isinstance(norm, bool):
        norm = "official" if norm else "none"
    steps = (config.get("iql") or {}).get("steps")
    notes = []
    for method in dict.fromkeys(r.method for r in runs):
        if method == "task-reward":
            notes.append((method, f"IQL for {steps} steps on the dataset's true reward, scaled as the IQL recipe does "
                                  "(r · 1000 / (R_max − R_min) on locomotion): the reference a learned reward "
                                  "should approach."))
            continue
        accs = [r.reward["info"].get("heldout_accuracy") for r in runs
                if r.method == method and r.reward and r.reward["info"].get("heldout_accuracy") is not None]
        acc = f"; held-out accuracy on non-tie labels {sum(accs) / len(accs):.3f}" if accs else ""
        notes.append((method, f"IQL for {steps} steps on the rewards of {_MODEL_NAMES.get(method, method)}, trained "
                              f"on {queries.get('num_queries', '?')} queries of H = {queries.get('segment_length', '?')} "
                              f"labelled by {teacher}{acc}; every transition relabelled and normalised with "
                              f"'{norm}'."))
    return notes
