"""The admin API: agreement (between annotators and with a scripted teacher), export, annotators,
releasing a queue, everyone's progress. Every route needs the admin token."""
# No `from __future__ import annotations`: FastAPI reads the route annotations at run time.

import dataclasses
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException
from fastapi import Query as QueryParam
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select

from ptrl.data.queries import QuerySet
from ptrl.errors import PtrlError
from ptrl.label import store
from ptrl.label.context import AppContext
from ptrl.label.export import agreement_report, label_rows, report_csv
from ptrl.label.schema import Query
from ptrl.teachers import make_teacher


class ExportIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)  # "yes" is not true
    majority: bool | None = None


class ReleaseIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    annotator: str = Field(max_length=64)


class AnnotatorIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    name: str = Field(max_length=80)  # checked (stripped, pattern, case-insensitive) by store.add_annotator
    admin: bool = False


def teacher_labels(ctx: AppContext, spec: str) -> dict[int, float]:
    """A scripted teacher's label of every query of the project, by query index (cached per spec)."""
    if spec in ctx.teacher_cache:
        return ctx.teacher_cache[spec]
    if ctx.dataset is None:
        raise HTTPException(409, "teacher agreement needs the dataset; start the server with --dataset")
    try:
        teacher = make_teacher(spec)
    except PtrlError as exc:
        raise HTTPException(422, f"teacher {spec!r}: {exc}") from None
    with ctx.db.session() as s:
        qs = list(s.execute(select(Query.idx, Query.start_0, Query.start_1)
                            .where(Query.project_id == ctx.project.id).order_by(Query.idx)))
    queries = QuerySet(starts_0=np.array([q[1] for q in qs], dtype=np.int64),
                       starts_1=np.array([q[2] for q in qs], dtype=np.int64),
                       segment_length=ctx.project.segment_length,
                       dataset_fingerprint=ctx.project.dataset_fingerprint, metadata={})
    prefs = teacher.label(ctx.dataset, queries, np.random.default_rng(0))
    ctx.teacher_cache[spec] = {int(q[0]): float(v) for q, v in zip(qs, prefs.labels)}
    return ctx.teacher_cache[spec]


def admin_router(ctx: AppContext) -> APIRouter:
    router = APIRouter(prefix="/api/admin")
    db, project, cfg = ctx.db, ctx.project, ctx.cfg
    _, Admin = ctx.dependencies()

    @router.get("/agreement")
    def agreement(_who: Admin, teacher: Annotated[str | None, QueryParam(max_length=200)] = None,
                  format: Annotated[Literal["json", "csv"], QueryParam()] = "json"):  # noqa: A002
        """Inter-annotator agreement and agreement with a scripted teacher (paper Figure 5b)."""
        spec = teacher if teacher is not None else (cfg.teacher if ctx.dataset is not None else None)
        tl = teacher_labels(ctx, spec) if spec else None
        report = agreement_report(label_rows(db, project.id), tl, spec)
        if format == "csv":
            return PlainTextResponse(report_csv(report), media_type="text/csv",
                                     headers={"Content-Disposition": f'attachment; filename="{project.name}-agreement.csv"'})
        return report

    @router.post("/export")
    def export_now(_who: Admin, body: ExportIn | None = None) -> dict:
        """Write the PreferenceSet to the server's --prefs-out now; `majority` applies to this export
        only (the autosave keeps the server's --majority setting)."""
        if cfg.prefs_out is None:
            raise HTTPException(409, "this server has no --prefs-out path")
        return ctx.save_export(majority=None if body is None else body.majority)

    @router.get("/annotators")
    def annotators(_who: Admin) -> dict:
        return {"annotators": [dataclasses.asdict(a) for a in store.list_annotators(db)]}

    @router.post("/annotators")
    def new_annotator(_who: Admin, body: AnnotatorIn) -> dict:
        """Create an annotator for this project; the token is shown once."""
        try:
            info, token = store.add_annotator(db, body.name, admin=body.admin,
                                              projects=() if body.admin else (project.name,))
        except PtrlError as exc:
            raise HTTPException(409, str(exc)[:300]) from None
        return {"annotator": dataclasses.asdict(info), "token": token,
                "login": f"/login?code={store.login_link(db, info.name)}"}  # works once

    @router.post("/release")
    def release(_who: Admin, body: ReleaseIn) -> dict:
        """Return an annotator's reserved, unlabelled queries to the pool."""
        try:
            n = store.release_queue(db, project.id, body.annotator)
        except PtrlError as exc:
            raise HTTPException(404, str(exc)) from None
        return {"annotator": body.annotator, "released": n}

    @router.get("/progress")
    def admin_progress(_who: Admin) -> dict:
        rows = []
        for a in store.list_annotators(db):
            if not store.can_access(db, a, project.id):
                continue
            p = store.progress(db, project.id, a.id)
            if not a.is_admin or p["done"] > 0:  # admins are listed once they label
                rows.append({"annotator": a.name, **p})
        return {"annotators": rows}

    return router
