"""Textures drawn with PIL: text plates and posters at physical glyph sizes, and tileable surfaces."""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

FONT_DIRS = (
    Path("/usr/share/fonts/truetype/dejavu"),
    Path("/usr/share/fonts/truetype/liberation"),
    Path("/usr/share/fonts/truetype/liberation2"),
)
BOLD_FONTS = (
    "DejaVuSans-Bold.ttf",
    "DejaVuSansCondensed-Bold.ttf",
    "LiberationSans-Bold.ttf",
    "LiberationSansNarrow-Bold.ttf",
)
REGULAR_FONTS = ("DejaVuSans.ttf", "DejaVuSansCondensed.ttf", "LiberationSans-Regular.ttf", "DejaVuSerif.ttf")
DEFAULT_FONT = "<pillow-default>"

RGB = tuple[int, int, int]


def string_seed(*parts: object) -> int:
    """A seed from strings that is the same in every process (``hash()`` is not)."""
    return zlib.crc32("/".join(str(p) for p in parts).encode())


def available_fonts(names: tuple[str, ...]) -> list[str]:
    """Paths of the fonts in ``names`` that exist here, in a fixed order; Pillow's own font when none does."""
    found = [str(d / n) for n in names for d in FONT_DIRS if (d / n).is_file()]
    return found or [DEFAULT_FONT]


@lru_cache(maxsize=512)
def load_font(path: str, size_px: int) -> ImageFont.FreeTypeFont:
    """The font at ``size_px`` (em size in pixels)."""
    if path == DEFAULT_FONT:
        return ImageFont.load_default(size_px)
    return ImageFont.truetype(path, size_px)


@lru_cache(maxsize=64)
def cap_ratio(path: str) -> float:
    """Height of a capital letter or digit as a fraction of the em size."""
    _, top, _, bottom = load_font(path, 200).getbbox("H0", anchor="ls")
    return (bottom - top) / 200.0


@dataclass(frozen=True)
class TextLine:
    """One line of a plate: ``glyph_m`` is the height of its capitals and digits in metres."""

    text: str
    glyph_m: float
    font: str
    colour: RGB


@dataclass(frozen=True)
class Word:
    """A word of a texture: its transcription and its box in texture coordinates (u0, v0, u1, v1 in [0, 1])."""

    text: str
    box: tuple[float, float, float, float]


@dataclass(frozen=True)
class Plate:
    """A drawn texture: ``pixels`` HxWx3 uint8, its physical ``size_m`` (width, height) and its words."""

    pixels: np.ndarray
    size_m: tuple[float, float]
    words: tuple[Word, ...]


def _font_for(line: TextLine, px_per_m: float) -> ImageFont.FreeTypeFont:
    return load_font(line.font, max(4, round(line.glyph_m * px_per_m / cap_ratio(line.font))))


def _draw_lines(
    draw: ImageDraw.ImageDraw,
    lines: list[TextLine],
    px_per_m: float,
    top_px: float,
    width_px: int,
    gap_m: float,
) -> list[Word]:
    """Draw ``lines`` centred horizontally from ``top_px`` down; returns their word boxes in pixels."""
    words: list[Word] = []
    y = top_px
    for line in lines:
        font = _font_for(line, px_per_m)
        y += line.glyph_m * px_per_m
        x = (width_px - font.getlength(line.text)) / 2
        draw.text((x, y), line.text, font=font, fill=line.colour, anchor="ls")
        start = 0
        for token in line.text.split(" "):
            if token:
                offset = font.getlength(line.text[:start])
                words.append(Word(token, draw.textbbox((x + offset, y), token, font=font, anchor="ls")))
            start += len(token) + 1
        y += gap_m * px_per_m
    return words


def _normalised(words: list[Word], width_px: int, height_px: int) -> tuple[Word, ...]:
    return tuple(
        Word(w.text, (w.box[0] / width_px, w.box[1] / height_px, w.box[2] / width_px, w.box[3] / height_px))
        for w in words
    )


def text_plate(
    lines: list[TextLine],
    background: RGB,
    px_per_m: float,
    padding_m: float,
    size_m: tuple[float, float] | None = None,
) -> Plate:
    """A sign with ``lines`` centred and stacked: ``size_m`` (width, height) or just large enough plus padding."""
    gap_m = 0.5 * min(line.glyph_m for line in lines)
    text_height_m = sum(line.glyph_m for line in lines) + gap_m * (len(lines) - 1)
    if size_m is None:
        widths = [_font_for(line, px_per_m).getlength(line.text) for line in lines]
        size_m = (max(widths) / px_per_m + 2 * padding_m, text_height_m + 2 * padding_m)
    width_px, height_px = round(size_m[0] * px_per_m), round(size_m[1] * px_per_m)
    image = Image.new("RGB", (width_px, height_px), background)
    draw = ImageDraw.Draw(image)
    top_px = (height_px - text_height_m * px_per_m) / 2
    words = _draw_lines(draw, lines, px_per_m, top_px, width_px, gap_m)
    return Plate(
        np.asarray(image), (width_px / px_per_m, height_px / px_per_m), _normalised(words, width_px, height_px)
    )


def poster(
    title: TextLine,
    body: list[TextLine],
    size_m: tuple[float, float],
    background: RGB,
    accent: RGB,
    px_per_m: float,
) -> Plate:
    """A poster of fixed ``size_m``: a coloured title band, shapes drawn from the title, then the body lines."""
    width_px, height_px = round(size_m[0] * px_per_m), round(size_m[1] * px_per_m)
    image = Image.new("RGB", (width_px, height_px), background)
    draw = ImageDraw.Draw(image)
    band_px = round((title.glyph_m * 2.2) * px_per_m)
    draw.rectangle((0, 0, width_px, band_px), fill=accent)
    words = _draw_lines(draw, [title], px_per_m, 0.6 * title.glyph_m * px_per_m, width_px, 0.0)
    rng = np.random.default_rng(string_seed("poster", title.text))
    shapes_top = band_px + 0.04 * px_per_m
    shapes_bottom = height_px * 0.62
    for _ in range(int(rng.integers(3, 7))):
        cx, cy = rng.uniform(0.1, 0.9) * width_px, rng.uniform(shapes_top, shapes_bottom)
        r = rng.uniform(0.04, 0.12) * width_px
        colour = tuple(int(c) for c in rng.integers(40, 230, 3))
        box = (cx - r, max(shapes_top, cy - r), cx + r, min(shapes_bottom, cy + r))
        (draw.ellipse if rng.random() < 0.5 else draw.rectangle)(box, fill=colour)
    body_words = _draw_lines(draw, body, px_per_m, shapes_bottom + 0.03 * px_per_m, width_px, 0.5 * title.glyph_m)
    return Plate(np.asarray(image), size_m, _normalised(words + body_words, width_px, height_px))


def _tile(size: int, seed: int, base: float, noise: float) -> np.ndarray:
    """Smooth grey value noise, size x size float32 around ``base``, tileable."""
    rng = np.random.default_rng(seed)
    field = np.zeros((size, size), np.float32)
    for cells, weight in ((4, 0.5), (16, 0.3), (64, 0.2)):
        coarse = rng.standard_normal((cells, cells)).astype(np.float32)
        reps = size // cells
        field += weight * np.kron(coarse, np.ones((reps, reps), np.float32))
    blurred = (field + np.roll(field, 1, 0) + np.roll(field, -1, 0) + np.roll(field, 1, 1) + np.roll(field, -1, 1)) / 5
    return base + noise * blurred


def _to_rgb(grey: np.ndarray) -> np.ndarray:
    return np.repeat(np.clip(grey * 255, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def wall_texture() -> np.ndarray:
    """Painted plaster, near-white so a vertex colour tints it: 256x256x3 uint8, one tile per metre."""
    return _to_rgb(_tile(256, 1, 0.93, 0.05))


def floor_texture(tile_colours: tuple[RGB, RGB]) -> np.ndarray:
    """Two-tone floor tiles with grout lines: 256x256x3 uint8, one texture per 1.2 m."""
    grey = _tile(256, 2, 1.0, 0.06)
    image = np.empty((256, 256, 3), np.float32)
    checker = ((np.arange(256)[:, None] // 128 + np.arange(256)[None, :] // 128) % 2).astype(bool)
    image[:] = np.array(tile_colours[0], np.float32)
    image[checker] = np.array(tile_colours[1], np.float32)
    image *= grey[..., None]
    grout = (np.arange(256) % 128) < 3
    image[grout, :] *= 0.6
    image[:, grout] *= 0.6
    return np.clip(image, 0, 255).astype(np.uint8)


def ceiling_texture() -> np.ndarray:
    """Acoustic ceiling tiles: 256x256x3 uint8, one texture per 1.2 m (two by two tiles)."""
    grey = _tile(256, 3, 0.9, 0.04)
    grid = (np.arange(256) % 128) < 4
    grey[grid, :] = 0.7
    grey[:, grid] = 0.7
    return _to_rgb(grey)


def wood_texture() -> np.ndarray:
    """Vertical wood grain for door leaves: 256x256x3 uint8 over the whole door."""
    rng = np.random.default_rng(4)
    x = np.arange(256, dtype=np.float32)
    grain = 0.85 + 0.08 * np.sin(x[None, :] * 0.35 + 3 * np.sin(np.arange(256)[:, None] * 0.02))
    grain = grain + 0.03 * rng.standard_normal((1, 256)).astype(np.float32)
    colour = np.array([150, 100, 60], np.float32)
    return np.clip(grain[..., None] * colour, 0, 255).astype(np.uint8)
