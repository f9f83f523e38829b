"""Reading a request's image: within its byte limit and deadline, and dropped, not kept, when refused."""

import asyncio
import contextlib
from collections.abc import AsyncGenerator, Callable

from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartParser
from starlette.requests import ClientDisconnect, Request

from app.api.errors import ApiError, ClientGone
from app.settings import Settings

#: Accepted Content-Types and the image format each names (None: the bytes' own format decides).
IMAGE_TYPES = {"image/png": "PNG", "image/jpeg": "JPEG", "image/jpg": "JPEG", "application/octet-stream": None}
#: Sent with an error answered before the body was read in full: the connection cannot carry another request.
CLOSE = {"Connection": "close"}


async def read_body(request: Request, limit: int, timeout_s: float, hold: Callable[[int], None] | None = None) -> bytes:
    """The body, refused with 413 as soon as it is known to exceed ``limit`` (never read in full first)
    and with 408 when it has not arrived within ``timeout_s``. ``hold(size)`` is told the bytes received
    so far and may refuse them (an ApiError): the rest is then read and dropped, and that error raised."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ApiError(
            413, "body_too_large", f"the body is {declared} bytes; the limit is {limit}: send a smaller image", CLOSE
        )
    chunks: list[bytes] = []
    size = 0
    refused: ApiError | None = None
    try:
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                size += len(chunk)
                if refused is not None:  # dropping the rest of a refused body
                    if size > limit:
                        break
                    continue
                if size > limit:
                    raise ApiError(
                        413, "body_too_large", f"the body exceeds {limit} bytes: send a smaller image", CLOSE
                    )
                if hold is not None:
                    try:
                        hold(size)
                    except ApiError as e:
                        refused, chunks = e, []
                        continue
                chunks.append(chunk)
    except TimeoutError:
        if refused is not None:
            raise refused from None
        raise ApiError(
            408,
            "body_timeout",
            f"the body did not arrive within {timeout_s:g} s ({size} bytes came): send it at once, or a smaller image",
            CLOSE,
        ) from None
    except ClientDisconnect:
        raise ClientGone() from None
    if refused is not None:
        raise refused
    return b"".join(chunks)


async def drain(request: Request, limit: int, timeout_s: float) -> None:
    """Read and drop an upload that is refused (429, 503), within the body's limits: the client then reads
    the answer instead of a reset connection, and nothing of the body is kept."""
    with contextlib.suppress(TimeoutError, ClientDisconnect, RuntimeError):
        size = 0
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    return


async def image_bytes(request: Request, settings: Settings, hold: Callable[[int], None] | None = None) -> bytes:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in IMAGE_TYPES and ctype != "multipart/form-data":
        raise ApiError(
            415,
            "unsupported_media_type",
            f"Content-Type {ctype or 'missing'} is not accepted; send the image "
            "as image/png or image/jpeg, or as the multipart/form-data field 'image'",
        )
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s, hold)
    if ctype != "multipart/form-data":
        return body

    async def once() -> AsyncGenerator[bytes, None]:
        yield body

    try:
        form = await MultiPartParser(request.headers, once(), max_files=1, max_fields=10).parse()
    except Exception as e:
        raise ApiError(400, "bad_multipart", f"the multipart body could not be parsed: {e}") from e
    field = form.get("image")
    if not isinstance(field, UploadFile):
        raise ApiError(422, "missing_image", "the multipart body needs a file field named 'image'")
    return await field.read()
