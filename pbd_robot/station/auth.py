"""Who may talk to the station: one ASGI guard in front of the whole application.

Deny by default. Every HTTP request and every WebSocket handshake passes through
:class:`Guard` before any route sees it:

- **Host.** Unless the service was started with ``--allow-remote``, the ``Host`` header
  must name a loopback address (``127.0.0.1``, ``localhost``, ``[::1]``): a page on
  another site that re-binds its name to 127.0.0.1 (DNS rebinding) is refused (403).
- **Authentication.** A request is authenticated by the session cookie
  (:data:`COOKIE`, HttpOnly, SameSite=Strict, issued in exchange for the token) or by
  ``Authorization: Bearer <token>`` (scripts). Everything but :data:`PUBLIC_PATHS`
  answers 401 without one, streams and WebSockets included (a WebSocket handshake is
  denied with an HTTP 401 response). ``/`` without a session shows the token form with
  status 401; ``/?token=...`` with the right token sets the cookie and redirects to ``/``,
  so the token leaves the address bar.
- **Origin (CSRF).** A state-changing request (anything but GET/HEAD/OPTIONS) and every
  WebSocket handshake that carries an ``Origin`` must come from the station's own origin
  (``http://`` + its Host); one from another origin is refused (403) even with a valid
  session. A state-changing request without ``Origin`` is accepted only with the bearer
  token: browsers send ``Origin`` on such requests, scripts send the token.

The token is never turned off. Tokens are compared in constant time.
"""

from __future__ import annotations

import hmac
import html
import secrets
import time
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlencode

COOKIE = "pbd_station_session"
PUBLIC_PATHS = frozenset({"/api/health"})
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
SESSION_MAX_AGE_S = 12 * 3600


def new_token() -> str:
    """A fresh random token (32 bytes, URL-safe)."""
    return secrets.token_urlsafe(32)


def host_name(host_header: str) -> str:
    """The name part of a Host header ('127.0.0.1:8765' -> '127.0.0.1', '[::1]:80' -> '::1')."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


class Guard:
    """ASGI middleware: the checks of the module docstring, in front of ``app``.

    token : the secret (printed at start); allow_remote : accept any Host header
    """

    def __init__(self, app, token: str, allow_remote: bool = False):
        if not token or len(token) < 16:
            raise ValueError("the station's token must be at least 16 characters")
        self.app = app
        self.token = token
        self.allow_remote = bool(allow_remote)
        self._sessions: dict[str, float] = {}       # session id -> expiry (monotonic) [s]

    # -- sessions
    def _new_session(self) -> str:
        sid = secrets.token_urlsafe(32)
        now = time.monotonic()
        self._sessions = {k: v for k, v in self._sessions.items() if v > now}
        self._sessions[sid] = now + SESSION_MAX_AGE_S
        return sid

    def _session_ok(self, sid: str | None) -> bool:
        if not sid:
            return False
        exp = self._sessions.get(sid)
        return exp is not None and exp > time.monotonic()

    def token_ok(self, candidate: str | None) -> bool:
        return bool(candidate) and hmac.compare_digest(candidate.encode(), self.token.encode())

    # -- ASGI
    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        path = scope.get("path", "")
        method = scope.get("method", "GET") if scope["type"] == "http" else "WEBSOCKET"
        host = headers.get("host", "")
        if not self.allow_remote and host_name(host) not in LOOPBACK_NAMES:
            return await self._deny(scope, receive, send, 403,
                                    f"host {host!r} refused: the station serves loopback only (--allow-remote)")
        bearer = headers.get("authorization", "")
        by_token = bearer[:7].lower() == "bearer " and self.token_ok(bearer[7:].strip())
        by_cookie = self._session_ok(_cookie(headers.get("cookie", "")))
        authed = by_token or by_cookie

        if scope["type"] == "http" and path == "/" and method in SAFE_METHODS:
            query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
            if "token" in query:
                if self.token_ok(query["token"][0]):
                    return await self._login(send)
                return await self._login_page(send, "That token is not this station's. Copy it again from the "
                                                    "terminal where pbd-robot serve runs.")
            if not authed:
                return await self._login_page(send, "")
        if path in PUBLIC_PATHS and method in SAFE_METHODS:
            return await self.app(scope, receive, send)
        if not authed:
            return await self._deny(scope, receive, send, 401, "not authenticated: open the address pbd-robot serve "
                                                               "printed, or send 'Authorization: Bearer <token>'")
        if method not in SAFE_METHODS:
            origin = headers.get("origin")
            if origin is not None:
                if origin.rstrip("/").lower() != f"http://{host}".lower():
                    return await self._deny(scope, receive, send, 403, f"cross-origin request from {origin!r} refused")
            elif not by_token:
                return await self._deny(scope, receive, send, 403, "a state-changing request with the session "
                                                                   "cookie must carry an Origin header")
            if headers.get("sec-fetch-site", "same-origin") not in ("same-origin", "none"):
                return await self._deny(scope, receive, send, 403, "cross-site request refused")
        return await self.app(scope, receive, send)

    async def _deny(self, scope, receive, send, status: int, text: str):
        body = ('{"detail": ' + _json_str(text) + "}").encode()
        hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        if scope["type"] == "websocket":
            # refuse the handshake; with the denial-response extension as an HTTP status
            if "websocket.http.response" in scope.get("extensions", {}):
                await send({"type": "websocket.http.response.start", "status": status, "headers": hdrs})
                await send({"type": "websocket.http.response.body", "body": body})
            else:
                await send({"type": "websocket.close", "code": 4000 + status})
            return
        await send({"type": "http.response.start", "status": status, "headers": hdrs})
        await send({"type": "http.response.body", "body": body})

    async def _login(self, send):
        sid = self._new_session()
        cookie = f"{COOKIE}={sid}; HttpOnly; SameSite=Strict; Path=/; Max-Age={SESSION_MAX_AGE_S}"
        await send({"type": "http.response.start", "status": 303,
                    "headers": [(b"location", b"/"), (b"set-cookie", cookie.encode()),
                                (b"cache-control", b"no-store"), (b"referrer-policy", b"no-referrer"),
                                (b"content-length", b"0")]})
        await send({"type": "http.response.body", "body": b""})

    async def _login_page(self, send, message: str):
        body = LOGIN_PAGE.replace("{message}", html.escape(message)).encode()
        await send({"type": "http.response.start", "status": 401,
                    "headers": [(b"content-type", b"text/html; charset=utf-8"),
                                (b"content-length", str(len(body)).encode()), (b"cache-control", b"no-store"),
                                (b"referrer-policy", b"no-referrer")]})
        await send({"type": "http.response.body", "body": body})


def _cookie(header: str) -> str | None:
    if not header:
        return None
    c = SimpleCookie()
    try:
        c.load(header)
    except Exception:
        return None
    m = c.get(COOKIE)
    return m.value if m is not None else None


def _json_str(text: str) -> str:
    import json
    return json.dumps(text)


def login_url(base: str, token: str) -> str:
    """The address to print: ``base`` with ``?token=...``."""
    return f"{base}/?{urlencode({'token': token})}"


LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>pbd-robot station: token</title>
<style>body{font:15px system-ui,sans-serif;margin:4em auto;max-width:34em;color:#222}
input{font:inherit;width:100%;padding:.4em;margin:.5em 0}button{font:inherit;padding:.4em 1.2em}
.msg{color:#b00}</style></head>
<body><h1>pbd-robot station</h1>
<p>This station moves a robot, so it needs its token. Open the address that
<code>pbd-robot serve</code> printed in its terminal, or paste the token here.</p>
<p class="msg">{message}</p>
<form method="get" action="/"><input name="token" type="password" autocomplete="off" autofocus
placeholder="token"><button type="submit">Open</button></form></body></html>
"""
