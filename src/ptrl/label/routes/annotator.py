"""The annotator API: the current query, labels (idempotent by request id), undo, and the videos."""
# No `from __future__ import annotations`: FastAPI reads the route annotations at run time.

import dataclasses
import logging
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, ConfigDict, Field

from ptrl.errors import PtrlError
from ptrl.label import store
from ptrl.label.context import AppContext
from ptrl.label.videos import AHEAD

log = logging.getLogger("ptrl.label")

_REQUEST_ID = dict(default=None, min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
MAX_ID = 2**31 - 1  # ids are database integers: anything larger is a client error, never an overflow


class LabelIn(BaseModel):
    # strict: `true` is not query 1, "4" and 4.0 are not 4, and the choice is exactly one of four words
    model_config = ConfigDict(extra="forbid", strict=True)
    query_id: int = Field(ge=1, le=MAX_ID)
    choice: Literal["left", "right", "equal", "skip"]
    request_id: str | None = Field(**_REQUEST_ID)


class UndoIn(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)
    request_id: str | None = Field(**_REQUEST_ID)


def annotator_router(ctx: AppContext) -> APIRouter:
    router = APIRouter(prefix="/api")
    db, project = ctx.db, ctx.project
    Who, _ = ctx.dependencies()

    def query_json(qid: int, idx: int, s0: int, s1: int) -> dict:
        return {"id": qid, "index": idx, "start_0": s0, "start_1": s1, "segment_length": project.segment_length,
                "videos": [f"/api/videos/{qid}/0", f"/api/videos/{qid}/1"]}

    @router.get("/me")
    def me(who: Who) -> dict:
        return {"annotator": who.name, "is_admin": who.is_admin, "project": project.name, "task": project.task,
                "progress": store.progress(db, project.id, who.id)}

    @router.get("/next")
    def next_query(who: Who) -> dict:
        """The annotator's current query (head of their queue) and progress; query null when done."""
        queue = store.next_queries(db, project.id, who.id, 1 + max(0, ctx.cfg.prefetch))
        if ctx.renderer is not None:
            for _qid, _idx, s0, s1 in queue:
                ctx.renderer.submit(s0, project.segment_length, AHEAD)
                ctx.renderer.submit(s1, project.segment_length, AHEAD)
        head = query_json(*queue[0]) if queue else None
        return {"query": head, "queued": [q[0] for q in queue[1:]], "progress": store.progress(db, project.id, who.id)}

    @router.post("/labels")
    def post_label(body: LabelIn, who: Who) -> dict:
        """Store a label; answered only after the commit. Retrying with the same request_id is safe."""
        ack = store.write_label(db, project.id, who.id, body.query_id, body.choice, body.request_id)
        if not ack.replayed:
            ctx.dirty = True
        return {"label": dataclasses.asdict(ack), "progress": store.progress(db, project.id, who.id)}

    @router.post("/undo")
    def post_undo(who: Who, body: UndoIn | None = None) -> dict:
        """Delete the annotator's most recent label; its query becomes the current one again."""
        ack = store.undo_last(db, project.id, who.id, None if body is None else body.request_id)
        if ack is not None and not ack.replayed:
            ctx.dirty = True
        return {"undone": None if ack is None else dataclasses.asdict(ack),
                "progress": store.progress(db, project.id, who.id)}

    @router.get("/labels")
    def get_labels(who: Who) -> dict:
        return {"labels": store.own_labels(db, project.id, who.id)}

    @router.get("/videos/{query_id}/{side}")
    def video(who: Who, query_id: Annotated[int, PathParam(ge=1, le=MAX_ID)],
              side: Annotated[int, PathParam(ge=0, le=1, description="0 = left (first) segment, 1 = right")]):
        """The mp4 of one side of a query in the caller's queue (ids only; paths never come from clients)."""
        _idx, s0, s1 = store.query_for(db, project.id, who.id, query_id)
        if ctx.renderer is None:
            raise HTTPException(503, "this server was started without a video source")
        try:
            path = ctx.renderer.get(s1 if side else s0, project.segment_length)
            if not path.is_file():  # (resolved inside the server's folder by the renderer)
                raise OSError("not a regular file")
        except (PtrlError, OSError) as exc:
            log.warning("video of query %d side %d unavailable: %s", query_id, side, exc)  # paths stay in the log
            raise HTTPException(404, "this video is not available; the admin's log says why") from None
        return FileResponse(path, media_type="video/mp4", headers={"Cache-Control": "private, max-age=3600"})

    return router
