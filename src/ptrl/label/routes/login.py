"""Login (by POST; a login link posts itself) and logout: sessions in the cookie, never tokens."""
# No `from __future__ import annotations`: FastAPI reads the route annotations at run time.

import json
from typing import Annotated

from fastapi import APIRouter, Request
from fastapi import Query as QueryParam
from fastapi.responses import HTMLResponse, RedirectResponse

from ptrl.label import sessions, store
from ptrl.label.context import COOKIE, AppContext


def _ttl(ctx: AppContext) -> float:
    return ctx.cfg.cookie_days * 24 * 3600


def _set_cookie(ctx: AppContext, resp, session_token: str) -> None:  # noqa: ANN001
    resp.set_cookie(COOKIE, session_token, httponly=True, samesite="lax", secure=ctx.cfg.secure_cookie,
                    max_age=int(_ttl(ctx)), path="/")


def renew_session(ctx: AppContext, request: Request, resp) -> None:  # noqa: ANN001
    """A session cookie in use is extended (server side and in the browser)."""
    tok = request.cookies.get(COOKIE, "")
    if tok.startswith("s.") and sessions.session_owner(ctx.db, tok, renew_ttl_s=_ttl(ctx)) is not None:
        _set_cookie(ctx, resp, tok)


def login_router(ctx: AppContext) -> APIRouter:
    router = APIRouter()
    ttl = _ttl(ctx)
    project, templates = ctx.project, ctx.templates

    def login_page(request: Request, error: str | None = None, status: int = 200, **extra) -> HTMLResponse:  # noqa: ANN003
        return templates.TemplateResponse(request, "login.html", {"project": project, "error": error, **extra},
                                          status_code=status)

    @router.get("/login", response_class=HTMLResponse)
    def login_link(request: Request, token: Annotated[str | None, QueryParam(max_length=200)] = None,
                   code: Annotated[str | None, QueryParam(max_length=200)] = None) -> HTMLResponse:
        """The login form; with `?code=` (a one-time link) or `?token=`, a page that posts it at once
        and drops it from the URL. The code is checked (and used up) by that post."""
        if code:
            return login_page(request, exchange=code, exchange_field="code")
        if token and store.authenticate(ctx.db, token) is None:
            return login_page(request, "That token is not valid.", 401)
        return login_page(request, exchange=token or None, exchange_field="token")

    @router.post("/login", response_class=HTMLResponse)
    async def login(request: Request):  # noqa: ANN202
        """Log in with a token or a one-time code in the body (form field or JSON): a new session in
        the cookie (never the token itself), then the page."""
        token, code = await _field_from_body(request, "token"), await _field_from_body(request, "code")
        who, session = None, None
        if code:
            redeemed = sessions.redeem_link(ctx.db, code, ttl)
            if redeemed is None:
                return login_page(request, "This login link was used already or has expired; ask for a new one.",
                                  401)
            who = store.authenticate(ctx.db, redeemed[1])
            session = redeemed[1]
        elif token:
            who = store.authenticate(ctx.db, token)
            session = sessions.start_session(ctx.db, who.id, ttl) if who is not None else None
        if who is None or session is None:
            return login_page(request, "That token is not valid.", 401)
        resp = RedirectResponse("/admin" if who.is_admin else "/", status_code=303)
        _set_cookie(ctx, resp, session)
        return resp

    @router.post("/logout")
    def logout(request: Request) -> RedirectResponse:
        tok = request.cookies.get(COOKIE, "")
        if tok.startswith("s."):
            sessions.end_session(ctx.db, tok)  # the cookie's session ends on the server too
        resp = RedirectResponse("/login", status_code=303)
        resp.delete_cookie(COOKIE, path="/")
        return resp

    return router


async def _field_from_body(request: Request, name: str) -> str | None:
    """Field `name` of a form or JSON body (the guard has capped its size and checked its type)."""
    kind = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    try:
        if kind == "application/json":
            data = json.loads(await request.body() or b"null")
            value = data.get(name) if isinstance(data, dict) else None
        else:
            value = (await request.form()).get(name)
    except (ValueError, UnicodeDecodeError):
        return None
    return value if isinstance(value, str) and 0 < len(value) <= 200 else None
