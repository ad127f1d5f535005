"""Cut an equirectangular 360-degree image (e.g. an Insta360 export) into perspective views.

Column ``u`` of a W-wide panorama looks at longitude ``(u + 0.5) / W * 360 - 180`` degrees, so the centre
column is heading 0 and a positive heading turns right (towards larger columns); row 0 is straight up.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from textinplace.datasets.layout import LayoutError, Pose, format_name, parse_pose
from textinplace.images import load_image

PANORAMA_HEADINGS = (0.0, 90.0, 180.0, 270.0)


@lru_cache(maxsize=32)
def _maps(
    panorama_size: tuple[int, int], heading_deg: float, fov_deg: float, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (height, width) float32 from view pixels to panorama pixels."""
    pano_w, pano_h = panorama_size
    width, height = size
    focal = width / 2 / np.tan(np.radians(fov_deg) / 2)
    x = np.arange(width, dtype=np.float64) + 0.5 - width / 2
    y = np.arange(height, dtype=np.float64) + 0.5 - height / 2
    x, y = np.meshgrid(x, y)
    longitude = np.radians(heading_deg) + np.arctan2(x, focal)
    latitude = -np.arctan2(y, np.hypot(x, focal))
    u = (np.degrees(longitude) + 180.0) / 360.0 * pano_w - 0.5
    v = (90.0 - np.degrees(latitude)) / 180.0 * pano_h - 0.5
    return np.mod(u, pano_w).astype(np.float32), v.astype(np.float32)


def cut_panorama(
    equirect: np.ndarray,
    headings_deg: tuple[float, ...] = PANORAMA_HEADINGS,
    fov_deg: float = 90.0,
    size: tuple[int, int] = (640, 480),
) -> list[np.ndarray]:
    """Perspective views (height, width, C) of ``equirect`` (H, W, C) at ``headings_deg``, level.

    ``fov_deg`` is the horizontal field of view and ``size`` the (width, height) of each view;
    bilinear interpolation, wrapping around the panorama's left and right edges.

    Raises:
        ValueError: ``equirect`` is not an image twice as wide as high (within 1 %).
    """
    if equirect.ndim not in (2, 3) or abs(equirect.shape[1] - 2 * equirect.shape[0]) > 0.01 * equirect.shape[1]:
        raise ValueError(f"expected an equirectangular image twice as wide as high, got shape {equirect.shape}")
    panorama_size = (equirect.shape[1], equirect.shape[0])
    views = []
    for heading in headings_deg:
        map_x, map_y = _maps(panorama_size, float(heading), float(fov_deg), tuple(size))
        views.append(cv2.remap(equirect, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP))
    return views


def cut_panorama_files(
    panoramas: list[Path], out: Path, fov_deg: float = 90.0, size: tuple[int, int] = (640, 480)
) -> list[Path]:
    """Cut each panorama file into four views saved under ``out`` as JPEG.

    A panorama named in the evaluation layout (``@x@y@floor@heading@name@.jpg``) gives views in that
    layout, their headings turned by 0, 90, 180 and 270 degrees; any other name gives ``NAME_hDDD.jpg``.
    """
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in panoramas:
        image = load_image(path)
        try:
            pose = parse_pose(path)
        except LayoutError:
            pose = None
        for turn, view in zip(PANORAMA_HEADINGS, cut_panorama(image, PANORAMA_HEADINGS, fov_deg, size)):
            if pose is None:
                name = f"{path.stem}_h{int(turn):03d}.jpg"
            else:
                heading = ((pose.heading or 0.0) - turn) % 360.0  # poses turn counter-clockwise, views clockwise
                name = format_name(
                    Pose(pose.x, pose.y, pose.floor, heading), f"{path.stem.split('@')[-2]}_h{int(turn):03d}"
                )
            target = out / name
            Image.fromarray(view).save(target, quality=95)
            written.append(target)
    return written
