"""Drawn test scenes: places on two floors that look the same except for their door numbers."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from textinplace.datasets.layout import Pose, format_name

FONT = "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf"


def draw_place(place: int, floor: int, jitter: int = 0, size: tuple[int, int] = (640, 480)) -> np.ndarray:
    """A corridor-like view: walls and a door whose colours depend on ``place`` only, and a door plate
    reading ``f"{floor}0{place + 1}"``. ``jitter`` shifts the camera a few pixels (another visit).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    width, height = size
    rng = np.random.default_rng(zlib.crc32(f"place{place}".encode()))
    wall = tuple(int(v) for v in rng.integers(60, 200, 3))
    door = tuple(int(v) for v in rng.integers(20, 120, 3))
    image = Image.new("RGB", size, wall)
    draw = ImageDraw.Draw(image)
    for _i in range(6):  # a few place-specific posters
        x0, y0 = (int(v) for v in rng.integers(0, [width - 80, height - 120]))
        draw.rectangle(
            [x0 + jitter, y0, x0 + 60 + jitter, y0 + 90], fill=tuple(int(v) for v in rng.integers(0, 255, 3))
        )
    draw.rectangle([220 + jitter, 120, 420 + jitter, 470], fill=door)
    draw.rectangle([250 + jitter, 40, 390 + jitter, 105], fill=(245, 245, 245))
    font = ImageFont.truetype(FONT, 44)
    draw.text((262 + jitter, 48), f"{floor}0{place + 1}", fill=(10, 10, 10), font=font)
    array = np.asarray(image).astype(np.int16)
    noise = np.random.default_rng(zlib.crc32(f"{place}-{floor}-{jitter}".encode())).integers(-6, 7, array.shape)
    return np.clip(array + noise, 0, 255).astype(np.uint8)


def write_two_floor_dataset(root: Path, places: int = 3, floors: tuple[int, int] = (1, 2)) -> Path:
    """``root/database`` and ``root/queries`` in the evaluation layout: each place on each floor, once
    in the database and once (shifted) as a query; places are 30 m apart."""
    for side, jitter in (("database", 0), ("queries", 6)):
        (root / side).mkdir(parents=True, exist_ok=True)
        for floor in floors:
            for place in range(places):
                pose = Pose(30.0 * place, 0.0, floor, 0.0)
                name = format_name(pose, f"f{floor}p{place}")
                Image.fromarray(draw_place(place, floor, jitter)).save(root / side / name, quality=95)
    return root
