"""Bearer-token auth, safe names, Host/Origin checks and bounded request bodies, shared by every service.

:class:`Guard` (pure ASGI) checks all of it before a route reads the body; :func:`token_dependency` stays on
the routes so their OpenAPI documents say which need the token."""

from __future__ import annotations

import gc
import re
import secrets
import socket
from collections.abc import Callable
from urllib.parse import urlsplit

from fastapi import Depends, HTTPException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.responses import JSONResponse

# Object and session names become directory names: letters, digits, '-', '_', '.', no leading dot.
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
_NAME_RE = re.compile(NAME_PATTERN)


def validate_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a safe store name, else raise ValueError saying why."""
    if not isinstance(name, str) or not _NAME_RE.match(name) or ".." in name:
        raise ValueError(
            f"invalid {what} {name!r}: use 1-64 letters, digits, '.', '_' or '-', starting with a letter "
            "or digit, and no '..'")
    return name


_bearer = HTTPBearer(auto_error=False)


def token_dependency(expected_token: str | None):
    """A FastAPI dependency that demands ``Authorization: Bearer <expected_token>``.

    With ``expected_token`` None the service runs open (only for tests that say so explicitly).
    """

    async def require_token(creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
        if expected_token is None:
            return
        if creds is None or creds.scheme.lower() != "bearer":
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "this action needs a bearer token",
                                headers={"WWW-Authenticate": "Bearer"})
        if not secrets.compare_digest(creds.credentials.encode(), expected_token.encode()):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "wrong token",
                                headers={"WWW-Authenticate": "Bearer"})

    return require_token


# ---------------------------------------------------------------------------------------------- the guard
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
# Content types a browser may send cross-origin without a CORS preflight ("simple requests").
_SIMPLE_TYPES = frozenset({"application/x-www-form-urlencoded", "multipart/form-data", "text/plain"})
LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def allowed_host_names(bind_host: str | None, extra=()) -> frozenset[str]:
    """The Host names a service answers: 127.0.0.1, localhost, ::1, the bind host and ``extra``
    (``LIGHTDOME_ALLOWED_HOSTS``; ``*`` allows any). A wildcard bind (0.0.0.0, ::) adds this machine's name
    and the addresses it resolves to; any other name or address (a LAN address the name does not resolve to,
    a DNS alias) must be listed."""
    names = {*LOCAL_HOSTS, *(h.strip().lower() for h in extra if h.strip())}
    if bind_host:
        names.add(bind_host.lower())
        if bind_host in ("0.0.0.0", "::"):  # this machine's name and the addresses it resolves to
            host = socket.gethostname()
            names.add(host.lower())
            try:
                name, aliases, addresses = socket.gethostbyname_ex(host)
                names.update(x.lower() for x in (name, *aliases, *addresses))
            except OSError:
                pass
    return frozenset(names)


def _host_name(value: str) -> str:
    """The name part of a Host header or an Origin's netloc: no port, IPv6 without brackets, lower case."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def default_protect(method: str, path: str) -> bool:
    """Default rule: every method but GET, HEAD and OPTIONS writes, starts work or costs: token."""
    return method not in SAFE_METHODS


class BodyTooLarge(Exception):
    """Raised from ``receive`` once a streamed body passes the limit (the Guard answers 413)."""


class Guard:
    """Pure ASGI middleware in front of every service: checked before the app sees a byte of the body.

    1. ``Host`` must name this service (``allowed_hosts``; DNS rebinding) -> 400.
    2. A protected request (``protect(method, path)``; default: every method but GET/HEAD/OPTIONS) needs
       ``Authorization: Bearer <token>`` when the service has a token -> 401, answered at once.
    3. A state-changing request (not GET/HEAD/OPTIONS) with an ``Origin`` must come from an allowed host,
       and without the token header it must not be a "simple" cross-origin type (form, text/plain) -> 403/415.
    4. ``Content-Length`` above ``max_body_bytes`` -> 413 at once; a chunked body is counted as it streams
       and stops with 413 as soon as it passes the limit, so at most the limit plus one chunk is read.

    Early answers to a request that still has a body coming say ``Connection: close``, so the server
    stops reading it.
    """

    def __init__(self, app, *, token: str | None, max_body_bytes: int, allowed_hosts=None,
                 protect: Callable[[str, str], bool] = default_protect):
        self.app = app
        self.token = token.encode() if token is not None else None
        self.max_body_bytes = max_body_bytes
        self.allowed_hosts = frozenset(allowed_hosts) if allowed_hosts is not None else allowed_host_names(None)
        self.protect = protect

    def _host_ok(self, name: str) -> bool:
        return "*" in self.allowed_hosts or name in self.allowed_hosts

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers: dict[str, str] = {}
        for k, v in scope.get("headers", ()):
            headers.setdefault(k.decode("latin-1").lower(), v.decode("latin-1"))
        method, path = scope["method"].upper(), scope.get("path", "")
        has_body = "transfer-encoding" in headers or headers.get("content-length", "0") not in ("", "0")

        async def refuse(status: int, detail: str, extra: dict | None = None):
            hdrs = dict(extra or {})
            if has_body:
                hdrs["connection"] = "close"
            await JSONResponse({"detail": detail}, status_code=status, headers=hdrs)(scope, receive, send)

        host = _host_name(headers.get("host", ""))
        if not self._host_ok(host):
            return await refuse(400, f"host {headers.get('host', '')!r} is not one this service answers to "
                                     "(LIGHTDOME_ALLOWED_HOSTS)")
        auth = headers.get("authorization")
        if self.token is not None and self.protect(method, path):
            scheme, _, cred = (auth or "").partition(" ")
            if scheme.lower() != "bearer" or not cred:
                return await refuse(401, "this action needs a bearer token", {"WWW-Authenticate": "Bearer"})
            if not secrets.compare_digest(cred.strip().encode(), self.token):
                return await refuse(401, "wrong token", {"WWW-Authenticate": "Bearer"})
        if method not in SAFE_METHODS:
            origin = headers.get("origin")
            if origin is not None:
                parts = urlsplit(origin)
                if not parts.hostname or not self._host_ok(_host_name(parts.netloc)):
                    return await refuse(403, f"cross-origin request from {origin!r} refused")
            ctype = headers.get("content-type", "").split(";", 1)[0].strip().lower()
            if auth is None and ctype in _SIMPLE_TYPES:
                return await refuse(415, f"a state-changing request with Content-Type {ctype!r} is refused: "
                                         "send application/json or the Authorization header")
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                return await refuse(400, f"invalid Content-Length {length!r}")
            if int(length) > self.max_body_bytes:
                return await refuse(413, f"request body of {int(length)} bytes exceeds the limit of "
                                         f"{self.max_body_bytes} bytes")
        if not has_body:
            return await self.app(scope, receive, send)

        limit = self.max_body_bytes
        state = {"read": 0, "over": False, "started": False}

        async def counted_receive():
            if state["over"]:
                raise BodyTooLarge()
            message = await receive()
            if message["type"] == "http.request":
                state["read"] += len(message.get("body", b""))
                if state["read"] > limit:
                    state["over"] = True
                    raise BodyTooLarge()
            return message

        too_large = JSONResponse({"detail": f"request body exceeds the limit of {limit} bytes"},
                                 status_code=413, headers={"connection": "close"})

        async def guarded_send(message):
            if state["over"]:  # whatever the app makes of the broken body, the answer is 413
                if message["type"] == "http.response.start" and not state["started"]:
                    state["started"] = True
                    await too_large(scope, _nothing, send)
                return
            if message["type"] == "http.response.start":
                state["started"] = True
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except BodyTooLarge:
            pass
        if state["over"] and not state["started"]:
            state["started"] = True
            await too_large(scope, _nothing, send)
        if state["over"]:
            # The exception that stopped the read sits in a reference cycle (its traceback holds the frame that
            # gathered up to the limit in chunks): collect it now, or each refused body stays in memory until
            # a full collection happens to run (measured: +96 MB per refused 300 MiB upload to the render service).
            gc.collect()


async def _nothing():
    return {"type": "http.disconnect"}


def install_guard(app, settings, protect: Callable[[str, str], bool] = default_protect) -> None:
    """Put a :class:`Guard` in front of ``app`` with a service's settings (token, body limit, host names)."""
    app.add_middleware(Guard, token=settings.token, max_body_bytes=settings.max_body_bytes,
                       allowed_hosts=settings.allowed_host_names(), protect=protect)
