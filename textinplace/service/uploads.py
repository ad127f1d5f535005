"""Uploads: a body-size cap on every request, the image out of a multipart form or a raw body, and its
decoding with one clear status per kind of bad input (413 too big, 415 not an image, 422 damaged)."""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from fastapi import HTTPException, Request, status
from PIL import Image, UnidentifiedImageError
from starlette.datastructures import UploadFile
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from textinplace.images import ImageLoadError, decode_image

MEDIA_TYPES = ("image/jpeg", "image/png", "image/webp", "image/bmp", "image/tiff")
SUFFIXES = {"JPEG": ".jpg", "PNG": ".png", "WEBP": ".webp", "BMP": ".bmp", "TIFF": ".tif"}
IMAGE_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "properties": {"image": {"type": "string", "format": "binary"}},
                "required": ["image"],
            }
        },
        **{media: {"schema": {"type": "string", "format": "binary"}} for media in MEDIA_TYPES},
    },
}


def too_large(max_bytes: int) -> HTTPException:
    return HTTPException(
        status.HTTP_413_CONTENT_TOO_LARGE,
        f"the request body is over the limit of {max_bytes} bytes; send a smaller image",
    )


class BodySizeLimit:
    """ASGI middleware: 413 for a body over ``max_bytes``, by its Content-Length before reading, or while
    it is read (chunked uploads), so no request makes the service hold more than the cap."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length", b"")
        if length.isdigit() and int(length) > self.max_bytes:
            error = too_large(self.max_bytes)
            await JSONResponse({"detail": error.detail}, error.status_code)(scope, receive, send)
            return
        received = 0

        async def limited() -> Message:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise too_large(self.max_bytes)
            return message

        await self.app(scope, limited, send)


@dataclass(frozen=True)
class Upload:
    """An uploaded image's bytes and its file name (None for a raw body)."""

    data: bytes
    filename: str | None


async def read_upload(request: Request) -> Upload:
    """The image of a multipart form (field ``image``) or of a raw ``image/*`` body.

    Raises:
        HTTPException: 415 for another content type, 422 for a form without ``image``.
    """
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media == "multipart/form-data":
        async with request.form(max_files=1, max_fields=8) as form:
            field = form.get("image")
            if not isinstance(field, UploadFile):
                raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "the form has no file field 'image'")
            return Upload(await field.read(), field.filename)
    if media.startswith("image/"):
        return Upload(await request.body(), None)
    raise HTTPException(
        status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
        "send the image as the multipart form field 'image' or as a raw image/jpeg or image/png body",
    )


@dataclass(frozen=True)
class DecodedImage:
    """An upload decoded: RGB uint8 (H, W, 3) pixels and the file suffix of its format."""

    pixels: np.ndarray
    suffix: str | None


def decode_upload(upload: Upload, max_pixels: int) -> DecodedImage:
    """Decode an upload, checking its header before its pixels.

    Raises:
        HTTPException: 413 over ``max_pixels``, 415 not an image, 422 empty, damaged, truncated or tiny.
    """
    if not upload.data:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "the upload is empty; send an image")
    try:
        with Image.open(io.BytesIO(upload.data)) as probe:  # reads the header only
            width, height, kind = probe.width, probe.height, probe.format
    except UnidentifiedImageError as error:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE, "not an image (no known image format); send a JPEG or PNG"
        ) from error
    except Image.DecompressionBombError as error:
        raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, f"too many pixels ({error})") from error
    except (OSError, SyntaxError, ValueError) as error:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"a damaged image header ({error})") from error
    if width * height > max_pixels:
        raise HTTPException(
            status.HTTP_413_CONTENT_TOO_LARGE,
            f"{width}x{height} pixels is over the limit of {max_pixels}; send a smaller image",
        )
    try:
        pixels = decode_image(upload.data, upload.filename or "upload")
    except ImageLoadError as error:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(error)) from error
    return DecodedImage(pixels, SUFFIXES.get(kind or ""))
