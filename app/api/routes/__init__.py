"""HTTP routes, one module per resource. Thin: parse and check the request, run the engine in the bounded
pool, answer with the shapes of ``schemas``."""

from fastapi import APIRouter

from app.api.routes import debug, ingest, neighbours, references, requests, segment, system
from app.api.routes.system import PRODUCT, VERSION

#: In the order the OpenAPI document lists them.
ROUTERS: tuple[APIRouter, ...] = (
    segment.router,
    neighbours.router,
    references.router,
    ingest.router,
    requests.router,
    debug.router,
    system.router,
)

__all__ = ["PRODUCT", "ROUTERS", "VERSION"]
