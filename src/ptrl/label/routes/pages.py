"""Server-rendered pages: login (a one-time link sets the cookie), the labelling page, the admin page."""
# No `from __future__ import annotations`: FastAPI reads the route annotations at run time.

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from ptrl.label import store
from ptrl.label.context import COOKIE, AppContext
from ptrl.label.instructions import SHORTCUTS


def pages_router(ctx: AppContext) -> APIRouter:
    router = APIRouter()
    project, templates = ctx.project, ctx.templates

    @router.get("/healthz", include_in_schema=False)
    def healthz() -> dict:
        """Liveness for scripts (no data, no auth)."""
        return {"ok": True}

    @router.get("/login", response_class=HTMLResponse)
    def login(request: Request, token: str | None = None) -> HTMLResponse:
        who = store.authenticate(ctx.db, token) if token else None
        if who is None:
            msg = "That token is not valid." if token else None
            return templates.TemplateResponse(request, "login.html", {"project": project, "error": msg},
                                              status_code=401 if token else 200)
        resp = RedirectResponse("/admin" if who.is_admin else "/", status_code=303)
        resp.set_cookie(COOKIE, token, httponly=True, samesite="lax", secure=ctx.cfg.secure_cookie,
                        max_age=60 * 60 * 24 * 90, path="/")
        return resp

    @router.post("/logout")
    def logout() -> RedirectResponse:
        resp = RedirectResponse("/login", status_code=303)
        resp.delete_cookie(COOKIE, path="/")
        return resp

    @router.get("/", response_class=HTMLResponse)
    def index(request: Request) -> HTMLResponse:
        who = ctx.page_user(request)
        if who is None:
            return templates.TemplateResponse(request, "login.html", {"project": project, "error": None},
                                              status_code=401)
        return templates.TemplateResponse(request, "label.html", {
            "project": project, "who": who, "shortcuts": SHORTCUTS,
            "instructions": project.instructions.strip().splitlines(),
        })

    @router.get("/admin", response_class=HTMLResponse)
    def admin_page(request: Request) -> HTMLResponse:
        who = ctx.page_user(request)
        if who is None or not who.is_admin:
            return templates.TemplateResponse(request, "login.html",
                                              {"project": project, "error": "The admin page needs the admin token."},
                                              status_code=401 if who is None else 403)
        return templates.TemplateResponse(request, "admin.html", {
            "project": project, "who": who, "teacher": ctx.cfg.teacher, "prefs_out": ctx.cfg.prefs_out,
            "annotators": store.list_annotators(ctx.db), "has_dataset": ctx.dataset is not None,
        })

    return router
