"""What every request passes before a route sees it: a body-size cap, JSON-only bodies, no duplicate
JSON keys, and the cross-site check that stops another page from acting with an annotator's cookie.

Cross-site requests (CSRF). A browser sends the login cookie with any request to this server,
including one a page from another origin makes (`SameSite=Lax` still lets a form POST from another
port of the same host through). So a state-changing request authenticated by the cookie must carry
`Origin` (or, failing that, `Referer`) naming this server's own origin, which a browser sets and a
page cannot forge. Its body, if any, must also be `application/json`, which a cross-site form or a
`no-cors` fetch cannot send without a CORS preflight that this server never grants. Requests with
`Authorization: Bearer` (scripts, the CLI) carry no ambient credentials and skip the origin check.
A per-session token would add nothing to these two checks against a browser; they are what the
OWASP cheat sheet calls "verifying origin with standard headers" plus a custom-content-type
requirement (docs/labelling.md, "Security").
"""
from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import urlsplit

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: Largest body accepted per path prefix, in bytes (first match wins); a label request is ~100 bytes.
BODY_LIMITS = (("/api/labels", 4096), ("/api/undo", 4096), ("/login", 4096), ("/logout", 1024),
               ("/api/admin/", 16384), ("/", 4096))
STATE_CHANGING = {"POST", "PUT", "PATCH", "DELETE"}
FORM_PATHS = {"/login", "/logout"}  # the two HTML forms (no JavaScript needed to log in or out)


class RequestGuard:
    """ASGI middleware: 413 before reading a too-large body, 415 for non-JSON bodies, 422 for
    duplicate JSON keys, 403 for cookie-authenticated state changes from another origin."""

    def __init__(self, app: ASGIApp, cookie: str, allowed_hosts: tuple[str, ...] | None = None) -> None:
        self.app, self.cookie, self.allowed_hosts = app, cookie, allowed_hosts

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        path, method = scope.get("path", "/"), scope.get("method", "GET")
        host = headers.get("host", "")
        if self.allowed_hosts is not None and host.rsplit(":", 1)[0].strip("[]") not in self.allowed_hosts:
            await _reply(send, 400, f"unexpected Host header (this server answers to {', '.join(self.allowed_hosts)})")
            return
        if method not in STATE_CHANGING:
            await self.app(scope, receive, send)
            return
        problem = self._cross_site(headers, path, scope)
        if problem:
            await _reply(send, 403, problem)
            return
        limit = next(n for prefix, n in BODY_LIMITS if path.startswith(prefix))
        declared = headers.get("content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > limit):
            await _reply(send, 413, f"request body over {limit} bytes")
            return
        body = await _read(receive, limit)
        if body is None:
            await _reply(send, 413, f"request body over {limit} bytes")
            return
        problem, status = _check_body(body, headers.get("content-type", ""), path)
        if problem:
            await _reply(send, status, problem)
            return
        await self.app(scope, _replay(body, receive), send)

    def _cross_site(self, headers: dict[str, str], path: str, scope: Scope) -> str | None:
        if headers.get("authorization", "").lower().startswith("bearer "):
            return None
        has_cookie = any(part.strip().startswith(f"{self.cookie}=") for part in headers.get("cookie", "").split(";"))
        if not has_cookie and path != "/login":  # nothing to act with (login: against login CSRF)
            return None
        claimed = headers.get("origin") or headers.get("referer")
        if not claimed:
            return None if not has_cookie and path == "/login" else \
                "state-changing request without Origin or Referer: refused (cross-site request protection)"
        origin = urlsplit(claimed)
        own_host = headers.get("host", "")
        if origin.netloc != own_host or origin.scheme not in ("http", "https"):
            return f"cross-site request refused: it came from {origin.scheme}://{origin.netloc}, not this server"
        return None


def _check_body(body: bytes, content_type: str, path: str) -> tuple[str | None, int]:
    if not body.strip():
        return None, 200
    kind = content_type.split(";", 1)[0].strip().lower()
    if path in FORM_PATHS and kind == "application/x-www-form-urlencoded":
        return None, 200
    if kind != "application/json":
        return "request bodies must be JSON (Content-Type: application/json)", 415
    try:
        json.loads(body, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as exc:
        return f"duplicate key {str(exc)[:40]!r} in the JSON body", 422
    except ValueError:
        return None, 200  # not JSON: the route's validation answers 422 with its own message
    return None, 200


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    seen: dict[str, Any] = {}
    for key, value in pairs:
        if key in seen:
            raise _DuplicateKey(key)
        seen[key] = value
    return seen


async def _read(receive: Receive, limit: int) -> bytes | None:
    """The whole body, or None as soon as it passes `limit` bytes (a chunked body has no length)."""
    chunks, size = [], 0
    while True:
        message = await receive()
        if message["type"] != "http.request":
            return b"".join(chunks)
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            return None
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replay(body: bytes, upstream: Receive) -> Receive:
    """The body already read, then the connection's own messages (its disconnect)."""
    sent = False

    async def receive() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await upstream()

    return receive


async def _reply(send: Send, status: int, detail: str) -> None:
    payload = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode()),
                            (b"cache-control", b"no-store"), (b"x-content-type-options", b"nosniff")]})
    await send({"type": "http.response.body", "body": payload})
