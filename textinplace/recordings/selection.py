"""Which frames of a recording go into a map, and on which floor: shared by every reader.

Keyframes, as mapping tools keep them: the first posed frame, then a frame once the camera has moved
``every_m`` metres or turned ``every_deg`` degrees from the last keyframe, or changed floor (0 for both
keeps every frame: a query run). A keyframe candidate that is blurred (variance of the Laplacian of its
grey image at 640 px on the longer side below ``blur_threshold``) is dropped, and the next frame is the
candidate. The default threshold, 50, was measured on 150 random IE Tower dev frames (real phone
walkthroughs, 1280x720): it drops 2 % of them, and 12 / 16 / 24 % of the same frames blurred by a 9 / 15
/ 25 px horizontal motion kernel (scene content spreads the score more than blur does, so an absolute
threshold catches only badly blurred frames; ``python benchmarks/recordings.py --blur`` reruns it).

Floors, which no recording carries: one floor for the whole run, ``round((z - z0) / floor_height_m)``
with z0 the first pose's height (or a given one), or a table of time ranges; every floor change along the run (a lift
ride shows as a z jump) is reported with its time and heights.
"""

from __future__ import annotations

import csv
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from textinplace.datasets.layout import Pose
from textinplace.recordings.conventions import heading_deg
from textinplace.recordings.track import Frame, RecordingError

BLUR_THRESHOLD = 50.0
BLUR_SIDE = 640
FLOOR_COLUMNS = ("start", "end", "floor")


@dataclass(frozen=True)
class SelectionConfig:
    """Frame selection.

    Attributes:
        every_m: metres moved that make a keyframe (0: every frame, unless every_deg says otherwise).
        every_deg: degrees turned that make a keyframe.
        blur_threshold: variance of the Laplacian below which a frame is dropped (0: keep blurred frames).
        camera_yaw_deg: added to every heading (a camera mounted sideways on the robot: 90 = looks left).
    """

    every_m: float = 1.0
    every_deg: float = 20.0
    blur_threshold: float = BLUR_THRESHOLD
    camera_yaw_deg: float = 0.0

    def __post_init__(self):
        for name in ("every_m", "every_deg", "blur_threshold"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class FloorRule:
    """How frames get their floor: ``floor`` for the whole run, ``floor_height_m`` from z (floor 0 at
    ``floor_zero_m``, default the first pose's height), or ``ranges`` of (start s, end s, floor), first
    match; at most one of them (none: floor 0)."""

    floor: int | None = None
    floor_height_m: float | None = None
    ranges: tuple[tuple[float, float, int], ...] = ()
    floor_zero_m: float | None = None

    def __post_init__(self):
        given = [self.floor is not None, self.floor_height_m is not None, bool(self.ranges)]
        if sum(given) > 1:
            raise ValueError("give one of a floor, a floor height or a floors table, not several")
        if self.floor_height_m is not None and not self.floor_height_m > 0:
            raise ValueError(f"floor height must be > 0 metres, got {self.floor_height_m}")

    def floor_at(self, timestamp: float, z: float, z0: float) -> int | None:
        """The floor of a frame at ``timestamp`` (s) and height ``z`` (m); None: outside every range."""
        if self.floor_height_m is not None:
            return int(round((z - z0) / self.floor_height_m))
        if self.ranges:
            return next((f for start, end, f in self.ranges if start <= timestamp <= end), None)
        return 0 if self.floor is None else self.floor


def read_floor_ranges(path: str | Path) -> tuple[tuple[float, float, int], ...]:
    """A floors table: CSV with columns ``start``, ``end`` (seconds, the recording's clock) and ``floor``.

    Raises:
        RecordingError: a missing file or column, a value that is not a number, an end before its start.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such floors table (CSV with columns start,end,floor)")
    ranges = []
    with path.open(newline="", encoding="utf-8-sig") as handle:
        reader = csv.DictReader(handle)
        missing = set(FLOOR_COLUMNS) - set(reader.fieldnames or ())
        if missing:
            raise RecordingError(f"{path}: columns {sorted(missing)} are missing; expected start,end,floor")
        for line, row in enumerate(reader, start=2):
            try:
                start, end, floor = float(row["start"]), float(row["end"]), int(row["floor"])
            except ValueError:
                raise RecordingError(f"{path}:{line}: start and end must be seconds and floor an integer") from None
            if end < start:
                raise RecordingError(f"{path}:{line}: end {end} is before start {start}")
            ranges.append((start, end, floor))
    if not ranges:
        raise RecordingError(f"{path}: no rows")
    return tuple(ranges)


def blur_score(image: np.ndarray) -> float:
    """Variance of the Laplacian of an RGB uint8 (H, W, 3) image's grey version at ``BLUR_SIDE`` px on
    its longer side (so the score does not depend on the resolution): low = blurred."""
    import cv2

    from textinplace.images import resize_long_side

    grey = cv2.cvtColor(resize_long_side(image, BLUR_SIDE), cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


@dataclass
class Summary:
    """What a selection kept and why it dropped the rest (filled while frames go through)."""

    frames: int = 0
    without_pose: int = 0
    without_floor: int = 0
    kept: int = 0
    near_last_keyframe: int = 0
    blurred: int = 0
    floors: Counter = field(default_factory=Counter)
    floor_changes: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "frames": self.frames,
            "kept": self.kept,
            "dropped": {
                "without_pose": self.without_pose,
                "without_floor": self.without_floor,
                "near_last_keyframe": self.near_last_keyframe,
                "blurred": self.blurred,
            },
            "kept_per_floor": {str(f): n for f, n in sorted(self.floors.items())},
            "floor_changes": self.floor_changes,
        }

    def line(self) -> str:
        """One line for people: what was kept and why the rest was dropped."""
        floors = ", ".join(f"floor {f}: {n}" for f, n in sorted(self.floors.items())) or "none"
        changes = "; ".join(
            f"floor {c['from']} -> {c['to']} at t={c['t']:.1f} s (z {c['z_from']:.2f} -> {c['z_to']:.2f} m)"
            for c in self.floor_changes
        )
        return (
            f"kept {self.kept} of {self.frames} frames ({floors}); dropped {self.without_pose} without a pose, "
            f"{self.without_floor} outside the floors table, {self.near_last_keyframe} near the last keyframe, "
            f"{self.blurred} blurred" + (f"; floor changes: {changes}" if changes else "")
        )


def select_frames(
    frames: Iterable[Frame], config: SelectionConfig, floors: FloorRule, summary: Summary
) -> Iterator[tuple[Frame, Pose, np.ndarray]]:
    """The kept frames in order with their layout pose (x, y, floor, heading) and (H, W, 3) image;
    ``summary`` counts every frame. A frame's image is decoded only when it is a keyframe candidate."""
    z0 = None
    last: tuple[np.ndarray, float, int] | None = None  # the last keyframe's position, heading, floor
    floor_before: tuple[int, float] | None = None
    for frame in frames:
        summary.frames += 1
        if frame.pose is None:
            summary.without_pose += 1
            continue
        position = frame.pose[:3, 3]
        z0 = (position[2] if floors.floor_zero_m is None else floors.floor_zero_m) if z0 is None else z0
        floor = floors.floor_at(frame.timestamp, position[2], z0)
        if floor is None:
            summary.without_floor += 1
            continue
        if floor_before is not None and floor != floor_before[0]:
            summary.floor_changes.append(
                {
                    "t": frame.timestamp,
                    "from": floor_before[0],
                    "to": floor,
                    "z_from": floor_before[1],
                    "z_to": position[2],
                }
            )
        floor_before = (floor, float(position[2]))
        heading = heading_deg(frame.pose, config.camera_yaw_deg)
        if last is not None and floor == last[2]:
            moved = float(np.hypot(*(position[:2] - last[0][:2])))
            turned = abs((heading - last[1] + 180.0) % 360.0 - 180.0)  # the smaller angle, [0, 180]
            if moved < config.every_m and turned < config.every_deg:
                summary.near_last_keyframe += 1
                continue
        image = frame.load()
        if config.blur_threshold and blur_score(image) < config.blur_threshold:
            summary.blurred += 1
            continue
        last = (position, heading, floor)
        summary.kept += 1
        summary.floors[floor] += 1
        yield frame, Pose(float(position[0]), float(position[1]), floor, round(heading, 1) % 360.0), image
