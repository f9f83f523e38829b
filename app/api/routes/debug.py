"""GET /debug[/{id}]: the debug view, one self-contained page (no CDN, no build step)."""

from importlib import resources
from typing import Annotated

from fastapi import APIRouter, Path
from fastapi.responses import HTMLResponse

router = APIRouter()

#: The page; its data comes from the API and needs the key.
DEBUG_PAGE = (resources.files("app.api") / "static" / "debug.html").read_text(encoding="utf-8")
#: The debug page runs its own inline script and loads only this origin's data and pictures (blob: URLs
#: of fetched images); no other site may frame it (clickjacking) or read its referrer.
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
    "img-src 'self' blob: data:; connect-src 'self'; form-action 'none'; base-uri 'none'; frame-ancestors 'none'",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
}


@router.get("/debug", response_class=HTMLResponse, summary="The debug view (upload an image, see why)")
async def debug_page() -> HTMLResponse:
    return HTMLResponse(DEBUG_PAGE, headers=PAGE_HEADERS)


@router.get("/debug/{request_id}", response_class=HTMLResponse, summary="The debug view of a recent request")
async def debug_request(request_id: Annotated[str, Path(max_length=64)]) -> HTMLResponse:
    return HTMLResponse(DEBUG_PAGE, headers=PAGE_HEADERS)
