"""Server-rendered pages: login (by POST; the login link posts itself), the labelling page, the admin page."""
# No `from __future__ import annotations`: FastAPI reads the route annotations at run time.

import json
from typing import Annotated

from fastapi import APIRouter, Request
from fastapi import Query as QueryParam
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

    def set_login_cookie(resp, token: str) -> None:  # noqa: ANN001
        resp.set_cookie(COOKIE, token, httponly=True, samesite="lax", secure=ctx.cfg.secure_cookie,
                        max_age=int(ctx.cfg.cookie_days * 24 * 3600), path="/")

    @router.get("/login", response_class=HTMLResponse)
    def login_link(request: Request, token: Annotated[str | None, QueryParam(max_length=200)] = None) -> HTMLResponse:
        """The login form; with a valid `?token=` a page that posts it at once and drops it from the URL."""
        who = store.authenticate(ctx.db, token) if token else None
        if token and who is None:
            return templates.TemplateResponse(request, "login.html", {"project": project,
                                                                      "error": "That token is not valid."},
                                              status_code=401)
        return templates.TemplateResponse(request, "login.html", {"project": project, "error": None,
                                                                  "exchange": token if who else None})

    @router.post("/login", response_class=HTMLResponse)
    async def login(request: Request):  # noqa: ANN202
        """Log in with the token in the body (form field or JSON `token`): sets the cookie, opens the page."""
        token = await _token_from_body(request)
        who = store.authenticate(ctx.db, token) if token else None
        if who is None:
            return templates.TemplateResponse(request, "login.html", {"project": project,
                                                                      "error": "That token is not valid."},
                                              status_code=401)
        resp = RedirectResponse("/admin" if who.is_admin else "/", status_code=303)
        set_login_cookie(resp, token)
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
        resp = templates.TemplateResponse(request, "label.html", {
            "project": project, "who": who, "shortcuts": SHORTCUTS,
            "instructions": project.instructions.strip().splitlines(),
        })
        if COOKIE in request.cookies:  # renewed while in use: an idle cookie expires after cookie_days
            set_login_cookie(resp, request.cookies[COOKIE])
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
        if COOKIE in request.cookies:
            set_login_cookie(resp, request.cookies[COOKIE])
        return resp

    return router


async def _token_from_body(request: Request) -> str | None:
    """`token` of a form or JSON body (the guard has capped its size and checked its type)."""
    kind = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    try:
        if kind == "application/json":
            data = json.loads(await request.body() or b"null")
            token = data.get("token") if isinstance(data, dict) else None
        else:
            token = (await request.form()).get("token")
    except (ValueError, UnicodeDecodeError):
        return None
    return token if isinstance(token, str) and 0 < len(token) <= 200 else None
