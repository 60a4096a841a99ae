"""The studio answers its own page only.

A local web app is reachable from any site the user visits (a page can post to
127.0.0.1, and DNS rebinding can give an attacker's name that address). So every request
must name a loopback host (or the one the studio was told to serve), a state-changing
request must be JSON (which a foreign page cannot send without a CORS preflight this
server never grants) and, when the browser says where it comes from, come from the
studio's own origin; bodies are bounded; responses carry conservative headers. Served
beyond loopback, a random token (from the printed URL, then an HttpOnly cookie) replaces
the Host check.
"""

from __future__ import annotations

import hmac
import json
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
# The largest real body is a member's values (72 numbers, ~4 kB); 1 MiB leaves room for any
# future bulk edit and refuses a flood long before it costs memory.
MAX_BODY_BYTES = 1 << 20
UNSAFE_METHODS = {"POST", "PUT", "PATCH", "DELETE"}
SAME_SITE_FETCHES = {"same-origin", "none"}  # Sec-Fetch-Site of the studio's own page, or a typed address
TOKEN_COOKIE = "crowdface_token"
SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    # connect-src blob:: three.js's GLTFLoader fetches a GLB's embedded textures (the irises)
    # through blob: URLs it makes itself; without it every eye renders untextured white.
    (b"content-security-policy", b"default-src 'self'; img-src 'self' data: blob:; connect-src 'self' blob:; "
                                  b"style-src 'self' 'unsafe-inline'; object-src 'none'; frame-ancestors 'none'; "
                                  b"base-uri 'none'"),
]


def _host_name(value: str) -> str:
    value = value.strip().lower()
    if value.startswith("["):  # [::1]:8765
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class StudioGuard:
    """ASGI middleware: Host and Origin checks, JSON-only state changes, a body limit, headers.
    Hand-written because Starlette's TrustedHostMiddleware covers the Host alone."""

    def __init__(self, app, allowed_hosts: tuple[str, ...] = LOOPBACK_NAMES, token: str | None = None):
        """With a `token` (a studio served beyond loopback) any Host is answered, but only to a
        browser that opened the printed URL once (`/?token=...`, kept in an HttpOnly cookie)
        or a client that sends it as the cookie: a foreign page can neither read nor guess it."""
        self.app = app
        self.allowed = {h.lower().strip("[]") for h in allowed_hosts}
        self.token = token

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        extra_headers = list(SECURITY_HEADERS)
        if self.token is not None:
            offered = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
            cookie = SimpleCookie(headers.get("cookie", ""))
            held = cookie[TOKEN_COOKIE].value if TOKEN_COOKIE in cookie else None
            if offered is not None and hmac.compare_digest(offered, self.token):
                extra_headers.append((b"set-cookie", f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; "
                                                     "Path=/".encode()))
            elif held is None or not hmac.compare_digest(held, self.token):
                return await _answer(send, 401, "open the studio with the URL it printed (it carries its token)")
        refusal = self._refusal(scope["method"], headers, scope.get("path", ""))
        if refusal:
            return await _answer(send, *refusal)
        received = 0

        async def bounded_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > MAX_BODY_BYTES:
                    raise BodyTooLarge
            return message

        async def with_headers(message):
            if message["type"] == "http.response.start":
                message = {**message, "headers": list(message.get("headers", [])) + extra_headers}
            await send(message)

        try:
            await self.app(scope, bounded_receive, with_headers)
        except BodyTooLarge:
            await _answer(send, 413, f"the request body is over {MAX_BODY_BYTES} bytes")

    def _refusal(self, method: str, headers: dict[str, str], path: str = "") -> tuple[int, str] | None:
        if self.token is None and _host_name(headers.get("host", "")) not in self.allowed:
            return 400, "this studio answers only requests addressed to it (Host must be one of " \
                        f"{', '.join(sorted(self.allowed))})"
        # Some reads cost minutes of work (a download deforms a batch, a coarse gallery is built):
        # another site's page must not start them with an <img>. Browsers say where a request
        # comes from (Sec-Fetch-Site); tools that do not (curl, scripts) are not refused.
        if path.startswith("/api/") and headers.get("sec-fetch-site", "same-origin") not in SAME_SITE_FETCHES:
            return 403, "requests from other sites are refused"
        if method in UNSAFE_METHODS:
            origin = headers.get("origin")
            if origin is not None and urlsplit(origin).netloc.lower() != headers.get("host", "").lower():
                return 403, "requests from other sites are refused"  # same origin: host and port
            length = headers.get("content-length")
            if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
                return 413, f"the request body is over {MAX_BODY_BYTES} bytes"
            if length not in (None, "0") and not headers.get("content-type", "").startswith("application/json"):
                return 415, "send the request body as JSON (Content-Type: application/json)"
        return None


class BodyTooLarge(Exception):
    pass


async def _answer(send, status: int, message: str) -> None:
    body = json.dumps({"error": message}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
                + SECURITY_HEADERS})
    await send({"type": "http.response.body", "body": body})
