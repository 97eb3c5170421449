"""Browser sessions and one-time login links.

A browser never holds an annotator's long-lived token. Logging in (with the token, or with a
one-time link) creates a session whose own random token goes into the HttpOnly cookie. The session
expires after `ttl` seconds without use and is extended whenever its owner opens a page. A login
link (`/login?code=…`) works once and only until it expires, so a link found later in a browser
history or a mail archive opens nothing. Revoking or rotating an annotator's token ends their
sessions and links too (docs/labelling.md, "Security").
"""
from __future__ import annotations

import secrets
import time

from sqlalchemy import delete

from ptrl.label.db import Database, hash_token
from ptrl.label.schema import BrowserSession, LoginLink

LINK_TTL_S = 7 * 24 * 3600.0


def create_link(db: Database, annotator_id: int, ttl_s: float = LINK_TTL_S) -> str:
    """A new one-time login code for the annotator (the link is /login?code=<code>)."""
    code = secrets.token_urlsafe(24)
    with db.session() as s:
        s.add(LoginLink(code_hash=hash_token(code), annotator_id=annotator_id, expires_at=time.time() + ttl_s))
    return code


def redeem_link(db: Database, code: str, session_ttl_s: float) -> tuple[int, str] | None:
    """(annotator id, new session token) for an unused, unexpired code, which is used up; else None."""
    if not code or len(code) > 256:
        return None
    now = time.time()
    with db.session() as s:
        link = s.get(LoginLink, hash_token(code))
        if link is None or link.used_at is not None or link.expires_at < now:
            return None
        link.used_at = now
        token = _new_session(s, link.annotator_id, session_ttl_s)
        return link.annotator_id, token


def start_session(db: Database, annotator_id: int, ttl_s: float) -> str:
    with db.session() as s:
        return _new_session(s, annotator_id, ttl_s)


def _new_session(s, annotator_id: int, ttl_s: float) -> str:  # noqa: ANN001
    token = "s." + secrets.token_urlsafe(24)  # the prefix tells sessions from annotator tokens
    s.add(BrowserSession(token_hash=hash_token(token), annotator_id=annotator_id, expires_at=time.time() + ttl_s))
    return token


def session_owner(db: Database, token: str, renew_ttl_s: float | None = None) -> int | None:
    """The annotator id of a live session token (extended by `renew_ttl_s` when given), else None."""
    now = time.time()
    with db.session() as s:
        row = s.get(BrowserSession, hash_token(token))
        if row is None or row.expires_at < now:
            return None
        if renew_ttl_s is not None:
            row.expires_at = max(row.expires_at, now + renew_ttl_s)
        return row.annotator_id


def end_all(s, annotator_id: int) -> None:  # noqa: ANN001
    """Inside a transaction: every session and unused link of the annotator stops working."""
    s.execute(delete(BrowserSession).where(BrowserSession.annotator_id == annotator_id))
    s.execute(delete(LoginLink).where(LoginLink.annotator_id == annotator_id))


def end_session(db: Database, token: str) -> None:
    with db.session() as s:
        s.execute(delete(BrowserSession).where(BrowserSession.token_hash == hash_token(token)))
