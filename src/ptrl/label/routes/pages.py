"""Server-rendered pages: the labelling page and the admin page (login and logout: `routes.login`)."""
# No `from __future__ import annotations`: FastAPI reads the route annotations at run time.

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from ptrl.label import store
from ptrl.label.context import AppContext
from ptrl.label.instructions import SHORTCUTS
from ptrl.label.routes.login import renew_session


def pages_router(ctx: AppContext) -> APIRouter:
    router = APIRouter()
    project, templates = ctx.project, ctx.templates

    @router.get("/healthz", include_in_schema=False)
    def healthz() -> dict:
        """Liveness for scripts (no data, no auth)."""
        return {"ok": True}

    @router.get("/", response_class=HTMLResponse)
    def index(request: Request) -> HTMLResponse:
        who = ctx.page_user(request)
        if who is None:
            return templates.TemplateResponse(request, "login.html", {"project": project, "error": None},
                                              status_code=401)
        resp = templates.TemplateResponse(request, "label.html", {
            "project": project, "who": who, "shortcuts": SHORTCUTS,
            "instructions": project.instructions.strip().splitlines(),
        })
        renew_session(ctx, request, resp)  # in use: extended; an idle session expires after cookie_days
        return resp

    @router.get("/admin", response_class=HTMLResponse)
    def admin_page(request: Request) -> HTMLResponse:
        who = ctx.page_user(request)
        if who is None or not who.is_admin:
            return templates.TemplateResponse(request, "login.html",
                                              {"project": project, "error": "The admin page needs the admin token."},
                                              status_code=401 if who is None else 403)
        resp = templates.TemplateResponse(request, "admin.html", {
            "project": project, "who": who, "teacher": ctx.cfg.teacher, "prefs_out": ctx.cfg.prefs_out,
            "annotators": store.list_annotators(ctx.db), "has_dataset": ctx.dataset is not None,
        })
        renew_session(ctx, request, resp)
        return resp

    return router
