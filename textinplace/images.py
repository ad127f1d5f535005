"""Robust image loading: any common format, EXIF rotation, bit depth and colour mode, clear errors."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

MIN_SIDE = 32
MAX_SIDE = 4096


class ImageLoadError(ValueError):
    """An image that cannot be used; the message names the file and what to do."""


def load_image(path: str | Path) -> np.ndarray:
    """Load an image as RGB uint8, upright by its EXIF orientation.

    Grayscale, palette, RGBA (composited on white), CMYK and 16-bit images are converted; images
    with a side over ``MAX_SIDE`` are downscaled with a warning.

    Returns:
        (H, W, 3) uint8 array.

    Raises:
        ImageLoadError: missing, unreadable, truncated or non-image files, and images smaller
            than ``MIN_SIDE`` pixels on a side.
    """
    path = Path(path)
    if not path.is_file():
        raise ImageLoadError(f"{path}: no such file")
    return _decode(path, path)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file as stored, from its header (the pixels are not decoded).

    Raises:
        ImageLoadError: a missing or non-image file.
    """
    try:
        with Image.open(path) as image:
            return image.size
    except (OSError, UnidentifiedImageError) as error:
        raise ImageLoadError(f"{path}: not a readable image ({error}); remove it or convert it to JPEG/PNG") from error


def decode_image(data: bytes, name: str = "upload") -> np.ndarray:
    """:func:`load_image` for an encoded image in memory (an upload); messages name it ``name``."""
    return _decode(io.BytesIO(data), name)


def _decode(source: Path | io.BytesIO, path: Path | str) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(source) as image:
                image.load()
                image = ImageOps.exif_transpose(image)
    except (UnidentifiedImageError, Image.DecompressionBombError, Image.DecompressionBombWarning) as error:
        raise ImageLoadError(f"{path}: not a readable image ({error}); remove it or convert it to JPEG/PNG") from error
    except (OSError, SyntaxError, ValueError) as error:
        raise ImageLoadError(f"{path}: the image is damaged or truncated ({error}); re-export or remove it") from error
    return _to_rgb8(image, path)


def _to_rgb8(image: Image.Image, path: Path | str) -> np.ndarray:
    if image.mode in ("I;16", "I;16B", "I;16L", "I"):
        array = np.asarray(image, dtype=np.float64)
        top = 65535.0 if array.max() > 255 else 255.0
        image = Image.fromarray(np.clip(array / top * 255.0 + 0.5, 0, 255).astype(np.uint8), mode="L")
    elif image.mode == "F":
        array = np.asarray(image, dtype=np.float64)
        image = Image.fromarray(np.clip(array * (255.0 if array.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8))
    if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
        rgba = image.convert("RGBA")
        background = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        image = Image.alpha_composite(background, rgba)
    image = image.convert("RGB")
    width, height = image.size
    if min(width, height) < MIN_SIDE:
        raise ImageLoadError(
            f"{path}: {width}x{height} pixels is too small (the shorter side needs at least {MIN_SIDE} px)"
        )
    if max(width, height) > MAX_SIDE:
        scale = MAX_SIDE / max(width, height)
        size = (max(MIN_SIDE, round(width * scale)), max(MIN_SIDE, round(height * scale)))
        warnings.warn(f"{path}: {width}x{height} downscaled to {size[0]}x{size[1]}", stacklevel=3)
        image = image.resize(size, Image.Resampling.LANCZOS)
    return np.ascontiguousarray(np.asarray(image, dtype=np.uint8))


def fit_long_side(width: int, height: int, long_side: int, multiple: int = 1) -> tuple[int, int]:
    """(width, height) scaled so the longer side is ``long_side``, each rounded to a multiple of ``multiple``."""
    scale = long_side / max(width, height)
    return (
        max(multiple, round(width * scale / multiple) * multiple),
        max(multiple, round(height * scale / multiple) * multiple),
    )


def resize_long_side(image: np.ndarray, long_side: int, multiple: int = 1) -> np.ndarray:
    """Resize an (H, W, 3) image with :func:`fit_long_side` (area interpolation when shrinking)."""
    import cv2

    width, height = fit_long_side(image.shape[1], image.shape[0], long_side, multiple)
    if (width, height) == (image.shape[1], image.shape[0]):
        return image
    shrinking = width < image.shape[1]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


def read_frames(source: str | Path, step_s: float = 1.0):
    """The frames of a stream, in order, as ``(name, seconds, frame)``: the images of a folder sorted by
    name, ``step_s`` apart, or a video file's frames every ``step_s`` seconds of its own time (OpenCV).
    ``frame`` is an RGB uint8 (H, W, 3) array, or the image's path for a folder (loaded by the caller, so
    that an unreadable file is one skipped frame, not the end of the stream).

    Raises:
        ImageLoadError: a source that is neither a folder of images nor a readable video.
    """

    from textinplace.datasets.layout import IMAGE_SUFFIXES

    source = Path(source)
    if step_s <= 0:
        raise ValueError(f"step must be positive, got {step_s}")
    if source.is_dir():
        images = sorted(p for p in source.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise ImageLoadError(f"{source}: no images in this folder (looked for {', '.join(IMAGE_SUFFIXES)})")
        for i, path in enumerate(images):
            yield path.name, i * step_s, path
        return
    if source.suffix.lower() not in VIDEO_SUFFIXES or not source.is_file():
        raise ImageLoadError(f"{source}: expected a folder of images or a video file ({', '.join(VIDEO_SUFFIXES)})")
    next_s = 0.0
    for seconds, index, frame in video_frames(source):
        if seconds + 1e-6 >= next_s:
            yield f"{source.name}#{index}", seconds, frame
            next_s = seconds + step_s


def video_frames(video: str | Path, start_s: float = 0.0):
    """(seconds since ``start_s``, index, RGB uint8 (H, W, 3)) of every frame of a video, in order (OpenCV).

    Raises:
        ImageLoadError: a file OpenCV cannot open.
    """
    import cv2

    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise ImageLoadError(f"{video}: OpenCV cannot open this video")
    index = 0
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            yield start_s + capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0, index, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()
