"""The evaluation layout: ``DATASET/database`` and ``DATASET/queries`` of ``@x@y@floor@heading@name@.jpg``.

Coordinates are metres, the floor an integer, the heading degrees. The two-field names of
VPR-methods-evaluation (``@east@north@zone@letter@...@``) are read too, with floor 0 and no heading.
A dataset may carry ``streams.csv`` (``query,frames,seconds``): the frames that precede each query.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from textinplace.atomic import write_atomically

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
STREAMS_FILE = "streams.csv"
STREAM_SIDES = ("database", "queries", "stream")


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


@dataclass(frozen=True)
class StreamFrames:
    """The frames that precede a query, oldest first (file names under ``database/``, ``queries/`` or
    ``stream/``), and how many seconds before the query each was taken (positive, decreasing)."""

    frames: tuple[str, ...]
    seconds: tuple[float, ...]


def stream_frame_path(root: str | Path, name: str) -> Path | None:
    """Where a stream frame ``name`` lies: ``root/<side>/name`` for the first side that holds it, else None."""
    for side in STREAM_SIDES:
        path = Path(root) / side / name
        if path.is_file():
            return path
    return None


def write_streams(path: str | Path, rows: Mapping[str, StreamFrames]) -> Path:
    """Write ``rows`` (query file name -> its stream) as ``streams.csv``, atomically, sorted by query."""

    def write(tmp: str) -> None:
        with open(tmp, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(["query", "frames", "seconds"])
            for query in sorted(rows):
                stream = rows[query]
                seconds = " ".join(repr(round(float(s), 3)) for s in stream.seconds)
                writer.writerow([query, " ".join(stream.frames), seconds])

    return write_atomically(path, write)


def _stream_row(root: Path, where: str, row: dict[str, str | None], has_seconds: bool) -> tuple[str, StreamFrames]:
    query, frames = (row.get("query") or "").strip(), (row.get("frames") or "").split()
    if not query:
        raise LayoutError(f"{where}: the query column is empty")
    if not (root / "queries" / query).is_file():
        raise LayoutError(f"{where}: query '{query}' is not a file under {root / 'queries'}")
    for frame in frames:
        if stream_frame_path(root, frame) is None:
            raise LayoutError(
                f"{where}: frame '{frame}' of query '{query}' is in none of {', '.join(f'{s}/' for s in STREAM_SIDES)}"
            )
    if not has_seconds:
        return query, StreamFrames(tuple(frames), tuple(float(len(frames) - k) for k in range(len(frames))))
    try:
        seconds = tuple(float(s) for s in (row.get("seconds") or "").split())
    except ValueError as error:
        raise LayoutError(f"{where}: seconds must be numbers ({error})") from None
    if len(seconds) != len(frames):
        raise LayoutError(f"{where}: {len(frames)} frames but {len(seconds)} seconds; give one time per frame")
    if any(s <= 0 for s in seconds) or any(a <= b for a, b in zip(seconds, seconds[1:])):
        raise LayoutError(
            f"{where}: seconds must be positive and decreasing (seconds before the query, oldest frame first)"
        )
    return query, StreamFrames(tuple(frames), seconds)


def read_streams(dataset_dir: str | Path) -> dict[str, StreamFrames]:
    """``dataset_dir/streams.csv`` as query file name -> its stream; without a ``seconds`` column the
    frames are taken 1 s apart (the newest 1 s before the query).

    Raises:
        LayoutError: no streams.csv, no ``query``/``frames`` column, a query or frame that is not in the
            dataset, a query listed twice, or seconds that do not fit; the message names the file and line.
    """
    root = Path(dataset_dir)
    path = root / STREAMS_FILE
    if not path.is_file():
        raise LayoutError(f"{path}: no such file; a stream dataset lists each query's preceding frames there")
    streams: dict[str, StreamFrames] = {}
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        columns = reader.fieldnames or []
        if not {"query", "frames"} <= set(columns):
            raise LayoutError(f"{path}: the header must hold 'query' and 'frames' (and 'seconds'); found {columns}")
        for row in reader:
            where = f"{path}:{reader.line_num}"
            query, stream = _stream_row(root, where, row, "seconds" in columns)
            if query in streams:
                raise LayoutError(f"{where}: query '{query}' is listed twice")
            streams[query] = stream
    return streams
