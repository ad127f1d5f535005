"""The evaluation layout: ``DATASET/database`` and ``DATASET/queries`` of ``@x@y@floor@heading@name@.jpg``.

Coordinates are metres, the floor an integer, the heading degrees. The two-field names of
VPR-methods-evaluation (``@east@north@zone@letter@...@``) are read too, with floor 0 and no heading.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


class LayoutError(ValueError):
    """A dataset folder or file name that does not follow the evaluation layout."""


@dataclass(frozen=True)
class Pose:
    """Where an image was taken: metres, integer floor, heading in degrees (None when unknown), and the
    building (None: the map's own; a map of several buildings names it in every pose, its floors are per building)."""

    x: float
    y: float
    floor: int = 0
    heading: float | None = None
    building: str | None = None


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


STREAMS_FILE = "streams.csv"
STREAM_SIDES = ("database", "queries", "stream")


@dataclass(frozen=True)
class StreamFrames:
    """The frames that precede one query in its stream, oldest first.

    Attributes:
        frames: (side, key) of each frame: its folder (``database``, ``queries`` or ``stream``) and its
            path relative to that folder (the key of its map).
        seconds: how long before the query each frame was taken (positive, decreasing).
    """

    frames: tuple[tuple[str, str], ...]
    seconds: tuple[float, ...]


def read_streams(root: str | Path) -> dict[str, StreamFrames]:
    """``root/streams.csv`` (columns ``query``, ``frames`` and optionally ``seconds``): query key ->
    its :class:`StreamFrames`. ``frames`` and ``seconds`` are space-separated; a frame is its file name
    (or ``SIDE/name`` where the name is under two sides); without ``seconds`` the frames are taken one
    second apart.

    Raises:
        LayoutError: a missing file or column, a query not under ``queries/``, a frame under none of
            ``database/``, ``queries/``, ``stream/``, a query in its own stream, bad or unordered seconds.
    """
    root = Path(root)
    path = root / STREAMS_FILE
    if not path.is_file():
        raise LayoutError(f"{path}: no streams file; write one with columns query,frames[,seconds]")
    keys = {
        side: {p.relative_to(root / side).as_posix() for p in list_images(root / side)}
        for side in STREAM_SIDES
        if (root / side).is_dir()
    }
    streams: dict[str, StreamFrames] = {}
    with path.open(newline="", encoding="utf-8-sig") as handle:
        reader = csv.DictReader(handle)
        missing = {"query", "frames"} - set(reader.fieldnames or ())
        if missing:
            raise LayoutError(f"{path}: columns {sorted(missing)} are missing; expected query,frames[,seconds]")
        for line, row in enumerate(reader, start=2):
            where = f"{path}:{line}"
            query, names = row["query"].strip(), row["frames"].split()
            if query not in keys.get("queries", ()):
                raise LayoutError(f"{where}: query '{query}' is not under {root / 'queries'}")
            frames = []
            for name in names:
                side, _, key = name.partition("/")
                if side in STREAM_SIDES and key in keys.get(side, ()):
                    frames.append((side, key))
                    continue
                found = [s for s in STREAM_SIDES if name in keys.get(s, ())]
                if not found:
                    raise LayoutError(f"{where}: frame '{name}' is under none of database/, queries/, stream/")
                if len(found) > 1:
                    raise LayoutError(
                        f"{where}: frame '{name}' is under {' and '.join(found)}; write it as SIDE/{name}"
                    )
                frames.append((found[0], name))
            if ("queries", query) in frames:
                raise LayoutError(f"{where}: query '{query}' is listed in its own stream")
            text = (row.get("seconds") or "").split()
            try:
                seconds = (
                    tuple(float(v) for v in text) if text else tuple(float(len(names) - i) for i in range(len(names)))
                )
            except ValueError:
                raise LayoutError(f"{where}: seconds must be numbers, got '{row['seconds']}'") from None
            if (
                len(seconds) != len(names)
                or any(s <= 0 for s in seconds)
                or list(seconds) != sorted(seconds, reverse=True)
            ):
                raise LayoutError(
                    f"{where}: expected {len(names)} positive seconds before the query, oldest (largest) first"
                )
            streams[query] = StreamFrames(tuple(frames), seconds)
    return streams


def write_streams(path: str | Path, rows: Iterable[tuple[str, Sequence[str], Sequence[float]]]) -> None:
    """Write a streams file: (query key, frame keys oldest first, seconds before the query) per row."""
    with Path(path).open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(("query", "frames", "seconds"))
        for query, frames, seconds in rows:
            writer.writerow((query, " ".join(frames), " ".join(f"{s:g}" for s in seconds)))
