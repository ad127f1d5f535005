"""The evaluation layout: ``DATASET/database`` and ``DATASET/queries`` of ``@x@y@floor@heading@name@.jpg``.

Coordinates are metres, the floor an integer, the heading degrees. The two-field names of
VPR-methods-evaluation (``@east@north@zone@letter@...@``) are read too, with floor 0 and no heading.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class LayoutError(ValueError):
    """A dataset folder or file name that does not follow the evaluation layout."""


@dataclass(frozen=True)
class Pose:
    """Where an image was taken: metres, integer floor, heading in degrees (None when unknown)."""

    x: float
    y: float
    floor: int = 0
    heading: float | None = None


def _float(text: str) -> float | None:
    try:
        return float(text)
    except ValueError:
        return None


def parse_pose(path: str | Path) -> Pose:
    """Read the pose from a file name ``@x@y@floor@heading@name@.jpg`` or ``@east@north@...@.jpg``.

    Raises:
        LayoutError: when the name holds no coordinates; the message names the file.
    """
    name = Path(path).name
    fields = Path(name).stem.split("@")
    if len(fields) < 4 or fields[0] != "":
        raise LayoutError(
            f"{path}: the file name has no coordinates; name it '@x@y@floor@heading@name@.jpg' "
            "(metres, integer floor, degrees), or '@east@north@...@.jpg' for one floor"
        )
    x, y = _float(fields[1]), _float(fields[2])
    if x is None or y is None:
        raise LayoutError(f"{path}: '{fields[1]}' and '{fields[2]}' must be coordinates in metres")
    if len(fields) == 7 and fields[-1] == "":
        floor = _float(fields[3])
        heading = _float(fields[4])
        if floor is not None and floor.is_integer() and heading is not None:
            return Pose(x, y, int(floor), heading)
    return Pose(x, y, 0, None)


def format_name(pose: Pose, name: str, suffix: str = ".jpg") -> str:
    """The file name that :func:`parse_pose` reads back as ``pose``; ``name`` must not contain '@'."""
    if "@" in name:
        raise LayoutError(f"image name '{name}' must not contain '@'")
    heading = 0.0 if pose.heading is None else pose.heading
    return f"@{pose.x:.2f}@{pose.y:.2f}@{pose.floor}@{heading:.1f}@{name}@{suffix}"


def list_images(folder: str | Path) -> list[Path]:
    """The image files of a folder (recursively), sorted by relative path.

    Raises:
        LayoutError: when the folder does not exist or holds no image.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise LayoutError(f"{folder}: no such folder")
    images = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise LayoutError(
            f"{folder}: no images found (looked for {', '.join(IMAGE_SUFFIXES)}); point to the folder that holds them"
        )
    return images


@dataclass(frozen=True)
class EvalDataset:
    """The two sides of a dataset in the evaluation layout, with their poses."""

    root: Path
    database: list[Path]
    queries: list[Path]
    database_poses: list[Pose]
    query_poses: list[Pose]


def load_eval_dataset(root: str | Path) -> EvalDataset:
    """Read ``root/database`` and ``root/queries`` and parse every pose.

    Raises:
        LayoutError: a missing or empty side, or a file name without coordinates.
    """
    root = Path(root)
    if not root.is_dir():
        raise LayoutError(f"{root}: no such dataset folder")
    sides = {}
    for side in ("database", "queries"):
        if not (root / side).is_dir():
            raise LayoutError(
                f"{root}: '{side}/' is missing; a dataset holds database/ and queries/ of @x@y@floor@heading@name@.jpg"
            )
        sides[side] = list_images(root / side)
    return EvalDataset(
        root=root,
        database=sides["database"],
        queries=sides["queries"],
        database_poses=[parse_pose(p) for p in sides["database"]],
        query_poses=[parse_pose(p) for p in sides["queries"]],
    )
