"""From the label database to a PreferenceSet, plus agreement statistics (paper Figure 5b).

Per-annotator export: one row per (annotator, query) label, skips kept as SKIP.
Majority export: one row per labelled query; the most frequent non-skip value wins, a tie between
values gives 0.5 (no clear preference); a query only ever skipped stays SKIP.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import itertools
from collections import Counter, defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from sqlalchemy import select

from ptrl.data.preferences import PreferenceSet
from ptrl.label.db import Database
from ptrl.label.schema import Annotator, Label, Project, Query
from ptrl.label.store import SKIP

CATEGORIES = (0.0, 0.5, 1.0)


@dataclasses.dataclass(frozen=True)
class LabelRow:
    query_index: int
    start_0: int
    start_1: int
    annotator: str
    value: float
    created_at: float


def label_rows(db: Database, project_id: int) -> list[LabelRow]:
    """Every stored label of the project, ordered by query then annotator."""
    with db.session() as s:
        stmt = (select(Query.idx, Query.start_0, Query.start_1, Annotator.name, Label.value, Label.created_at)
                .join(Query, Query.id == Label.query_id).join(Annotator, Annotator.id == Label.annotator_id)
                .where(Label.project_id == project_id).order_by(Query.idx, Annotator.name))
        return [LabelRow(*r) for r in s.execute(stmt)]


def majority_value(values: Sequence[float]) -> float:
    """Majority of labels in {0, 0.5, 1, SKIP}: skips ignored; a tie between values gives 0.5."""
    valid = [v for v in values if v != SKIP]
    if not valid:
        return SKIP
    counts = Counter(valid).most_common()
    top = [v for v, c in counts if c == counts[0][1]]
    return top[0] if len(top) == 1 else 0.5


def export_preferences(db: Database, project_id: int, *, majority: bool = False):
    """The project's labels as a `ptrl.data.preferences.PreferenceSet` (teacher "human")."""
    with db.session() as s:
        p = s.get(Project, project_id)
        meta = {"source": "ptrl.label", "project": p.name, "task": p.task, "k": p.k,
                "num_queries": p.num_queries, "mode": "majority" if majority else "per-annotator"}
        H, fingerprint = p.segment_length, p.dataset_fingerprint
    rows = label_rows(db, project_id)
    if majority:
        by_q: dict[int, list[LabelRow]] = defaultdict(list)
        for r in rows:
            by_q[r.query_index].append(r)
        qs = sorted(by_q)
        s0 = [by_q[q][0].start_0 for q in qs]
        s1 = [by_q[q][0].start_1 for q in qs]
        labels = [majority_value([r.value for r in by_q[q]]) for q in qs]
        annot = ["+".join(sorted(r.annotator for r in by_q[q])) for q in qs]
        times = [max(r.created_at for r in by_q[q]) for q in qs]
        meta["query_index"] = qs
    else:
        s0 = [r.start_0 for r in rows]
        s1 = [r.start_1 for r in rows]
        labels = [r.value for r in rows]
        annot = [r.annotator for r in rows]
        times = [r.created_at for r in rows]
        meta["query_index"] = [r.query_index for r in rows]
    return PreferenceSet(
        starts_0=np.asarray(s0, dtype=np.int64), starts_1=np.asarray(s1, dtype=np.int64), segment_length=H,
        labels=np.asarray(labels, dtype=np.float64), annotators=np.asarray(annot, dtype=str),
        timestamps=np.asarray(times, dtype=np.float64), teacher="human", dataset_fingerprint=fingerprint,
        metadata=meta,
    )


def write_export(db: Database, project_id: int, path: str | Path, *, majority: bool = False):
    """Export and save to `path` (PreferenceSet.save); returns the set."""
    prefs = export_preferences(db, project_id, majority=majority)
    prefs.save(path)
    return prefs


# ---------------------------------------------------------------------------------------------
# Agreement


def cohen_kappa(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Cohen's kappa of two raters over the same items (categories 0, 0.5, 1); None if undefined."""
    n = len(a)
    if n == 0:
        return None
    po = sum(x == y for x, y in zip(a, b)) / n
    ca, cb = Counter(a), Counter(b)
    pe = sum(ca[c] * cb[c] for c in CATEGORIES) / (n * n)
    return None if pe >= 1.0 else (po - pe) / (1.0 - pe)


def fleiss_kappa(items: Sequence[Sequence[float]]) -> float | None:
    """Fleiss' kappa over items rated by >= 2 raters (the raters per item may differ)."""
    items = [it for it in items if len(it) >= 2]
    if not items:
        return None
    p_items, totals, n_all = [], Counter(), 0
    for it in items:
        c = Counter(it)
        m = len(it)
        p_items.append((sum(v * v for v in c.values()) - m) / (m * (m - 1)))
        totals.update(c)
        n_all += m
    p_bar = sum(p_items) / len(p_items)
    p_e = sum((totals[c] / n_all) ** 2 for c in CATEGORIES)
    return None if p_e >= 1.0 else (p_bar - p_e) / (1.0 - p_e)


def _agree(a: Sequence[float], b: Sequence[float]) -> dict:
    n = len(a)
    strict = [(x, y) for x, y in zip(a, b) if x != 0.5 and y != 0.5]
    return {
        "n": n,
        "agreement": None if n == 0 else sum(x == y for x, y in zip(a, b)) / n,
        "n_strict": len(strict),
        "agreement_strict": None if not strict else sum(x == y for x, y in strict) / len(strict),
        "cohen_kappa": cohen_kappa(a, b),
    }


def agreement_report(rows: Sequence[LabelRow], teacher: Mapping[int, float] | None = None,
                     teacher_spec: str | None = None) -> dict:
    """Pairwise annotator agreement, Fleiss' kappa, and each annotator's agreement with a teacher.

    Skipped labels are left out. `agreement_strict` counts only items where neither side said
    "equal". `teacher` maps query index -> the scripted teacher's label.
    """
    by_ann: dict[str, dict[int, float]] = defaultdict(dict)
    by_q: dict[int, list[float]] = defaultdict(list)
    for r in rows:
        if r.value == SKIP:
            continue
        by_ann[r.annotator][r.query_index] = r.value
        by_q[r.query_index].append(r.value)
    names = sorted(by_ann)
    pairs = []
    for x, y in itertools.combinations(names, 2):
        common = sorted(set(by_ann[x]) & set(by_ann[y]))
        pairs.append({"a": x, "b": y, **_agree([by_ann[x][q] for q in common], [by_ann[y][q] for q in common])})
    annotators = [{"annotator": n, "labels": len(by_ann[n])} for n in names]
    report = {
        "annotators": annotators,
        "pairwise": pairs,
        "fleiss_kappa": fleiss_kappa(list(by_q.values())),
        "items_with_2plus": sum(len(v) >= 2 for v in by_q.values()),
        "teacher": teacher_spec,
        "teacher_agreement": [],
    }
    if teacher is not None:
        out = []
        for n in names + ["majority"]:
            if n == "majority":
                mine = {q: majority_value(v) for q, v in by_q.items()}
            else:
                mine = by_ann[n]
            common = sorted(q for q in mine if q in teacher and teacher[q] != SKIP)
            out.append({"annotator": n, **_agree([mine[q] for q in common], [float(teacher[q]) for q in common])})
        report["teacher_agreement"] = out
    return report


def report_csv(report: Mapping) -> str:
    """The agreement report as CSV: one row per pair or per (annotator, teacher)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["kind", "a", "b", "n", "agreement", "n_strict", "agreement_strict", "cohen_kappa"])

    def fmt(v):  # noqa: ANN001, ANN202
        return "" if v is None else (f"{v:.6f}" if isinstance(v, float) else v)

    for r in report["pairwise"]:
        w.writerow(["pair", r["a"], r["b"], r["n"], fmt(r["agreement"]), r["n_strict"],
                    fmt(r["agreement_strict"]), fmt(r["cohen_kappa"])])
    for r in report["teacher_agreement"]:
        w.writerow(["teacher", r["annotator"], report["teacher"], r["n"], fmt(r["agreement"]), r["n_strict"],
                    fmt(r["agreement_strict"]), fmt(r["cohen_kappa"])])
    fk = report["fleiss_kappa"]
    w.writerow(["fleiss", "all", "", report["items_with_2plus"], "", "", "", fmt(fk)])
    return buf.getvalue()


