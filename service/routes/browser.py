"""The browser participant (``web/``, ``docs/meeting.md``): the meeting page's static assets, and
the tickets that let the page's WebSocket through the HTTPS edge to its tenant's zenoh bridge.

- ``GET /meet/``: the page (built by ``make web`` into ``web/dist``; ``--web-dir`` elsewhere),
  same origin as the API, with a content security policy that lets it reach only this origin.
- ``POST /v1/zenoh/tickets``: a tenant key (not a speaker's own: the page only receives) gets a
  ticket for its tenant's bridge, valid :data:`TICKET_LIFETIME_S`.
- ``GET /v1/zenoh/authorise``: nginx's ``auth_request`` for ``/zenoh/<tenant>/``
  (``deploy/nginx/facecodec-service.conf``): 204 when the request's ``ticket`` is valid for that
  tenant, else 401 (no ticket, expired or forged) or 403 (another tenant's). The bridge's own
  WebSocket is anonymous and listens on loopback only; this check is what stands before it.

A ticket is ``<tenant>.<expiry>.<HMAC-SHA256>`` under a key derived from the admin key, so every
instance sharing that key checks every instance's tickets, and a ticket cannot be made without it.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from fastapi import APIRouter, FastAPI, Request, Response, status
from fastapi.responses import FileResponse, RedirectResponse

from service import schemas
from service.routes.common import COMMON_RESPONSES, TenantKey

__all__ = ["TICKET_LIFETIME_S", "add_page", "router"]

#: How long a ticket opens its tenant's bridge (seconds): the page asks a new one per connection.
TICKET_LIFETIME_S = 60
BRIDGE_PATH = "/zenoh/{tenant}/"
#: What the page may load and reach: its own origin only (no CDN, nothing fetched elsewhere).
CONTENT_SECURITY_POLICY = (
    "default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; connect-src 'self' wss: ws:; "
    "img-src 'self' data:; style-src 'self' 'unsafe-inline'; frame-ancestors 'none'"
)
PAGE_FILES = {"": "index.html", "index.html": "index.html", "main.js": "main.js"}

router = APIRouter(prefix="/v1/zenoh", tags=["browser"], responses=COMMON_RESPONSES)


def _ticket_key(admin_key: str) -> bytes:
    return hashlib.sha256(b"facecodec zenoh tickets\x00" + admin_key.encode()).digest()


def _signature(key: bytes, tenant: str, expiry: int) -> str:
    return hmac.new(key, f"{tenant}.{expiry}".encode(), hashlib.sha256).hexdigest()


def make_ticket(admin_key: str, tenant: str, *, now: float | None = None) -> tuple[str, int]:
    """A ticket for ``tenant``'s bridge and its expiry (unix seconds)."""
    expiry = int(time.time() if now is None else now) + TICKET_LIFETIME_S
    return f"{tenant}.{expiry}.{_signature(_ticket_key(admin_key), tenant, expiry)}", expiry


def check_ticket(admin_key: str, ticket: str, tenant: str, *, now: float | None = None) -> int:
    """The HTTP status the bridge of ``tenant`` answers ``ticket`` with: 204, 401 or 403."""
    parts = ticket.split(".")
    if len(parts) != 3 or not parts[1].isdigit() or len(parts[1]) > 12:
        return status.HTTP_401_UNAUTHORIZED
    owner, expiry_text, given = parts
    expiry = int(expiry_text)
    if not hmac.compare_digest(given, _signature(_ticket_key(admin_key), owner, expiry)):
        return status.HTTP_401_UNAUTHORIZED
    if expiry < (time.time() if now is None else now):
        return status.HTTP_401_UNAUTHORIZED
    return status.HTTP_204_NO_CONTENT if owner == tenant else status.HTTP_403_FORBIDDEN


@router.post("/tickets", response_model=schemas.ZenohTicket)
def issue_ticket(principal: TenantKey, request: Request) -> schemas.ZenohTicket:
    """A ticket that opens this tenant's zenoh bridge (``/zenoh/<tenant>/?ticket=...``) for
    :data:`TICKET_LIFETIME_S` seconds: the meeting page's WebSocket carries it."""
    assert principal.tenant is not None
    ticket, expiry = make_ticket(request.app.state.settings.admin_key, principal.tenant)
    return schemas.ZenohTicket(
        ticket=ticket, expires_at=expiry, path=BRIDGE_PATH.format(tenant=principal.tenant)
    )


@router.get("/authorise", status_code=204, include_in_schema=False)
def authorise(request: Request) -> Response:
    """nginx's ``auth_request``: the original request (``X-Original-URI``) is ``/zenoh/<tenant>/``
    with a ``ticket`` for that tenant."""
    original = urlsplit(request.headers.get("x-original-uri", ""))
    parts = original.path.split("/")
    if len(parts) < 3 or parts[1] != "zenoh" or not parts[2]:
        return Response(status_code=status.HTTP_403_FORBIDDEN)
    tickets = parse_qs(original.query).get("ticket", [])
    if len(tickets) != 1:
        return Response(status_code=status.HTTP_401_UNAUTHORIZED)
    code = check_ticket(request.app.state.settings.admin_key, tickets[0], parts[2])
    return Response(status_code=code)


def add_page(app: FastAPI, web_dir: Path | None) -> None:
    """Serve the built page from ``web_dir`` at ``/meet/`` (nothing when it is not built)."""
    if web_dir is None:
        return

    @app.get("/meet", include_in_schema=False)
    def meet_redirect() -> RedirectResponse:
        return RedirectResponse("/meet/", status_code=status.HTTP_308_PERMANENT_REDIRECT)

    @app.get("/meet/{name:path}", include_in_schema=False)
    def page(name: str) -> Response:
        file = PAGE_FILES.get(name)
        if file is None or not (web_dir / file).is_file():
            return Response(status_code=status.HTTP_404_NOT_FOUND)
        path = web_dir / file
        media = "text/javascript" if file.endswith(".js") else "text/html"
        return FileResponse(
            path,
            media_type=media,
            headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY, "Cache-Control": "no-cache"},
        )
