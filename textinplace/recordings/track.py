"""What every reader yields (:class:`Frame`) and the poses it interpolates them from (:class:`PoseTrack`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from textinplace.recordings.conventions import pose_matrix, slerp


class RecordingError(ValueError):
    """A recording that cannot be read as asked; the message names the file, topic or field."""


@dataclass(frozen=True)
class Frame:
    """One image of a recording, in time order.

    Attributes:
        timestamp: seconds (a bag's header stamp, a trajectory's time, or the frame's order).
        name: a short token for the file name (no '@').
        pose: (4, 4) camera-to-world, OpenCV camera axes, world z up (:mod:`~textinplace.recordings.conventions`),
            or None when the recording has no pose near this frame.
        load: decodes the image: an RGB uint8 (H, W, 3) array.
    """

    timestamp: float
    name: str
    pose: np.ndarray | None
    load: Callable[[], np.ndarray]


class PoseTrack:
    """Poses over time, interpolated: linear in position, slerp in rotation.

    Args:
        times: (N,) seconds, any order (sorted here; repeated times keep the last pose).
        positions: (N, 3) metres.
        quaternions: (N, 4) (x, y, z, w).
        source: named in errors (a file or a topic).

    Raises:
        RecordingError: mismatched shapes or no pose at all.
    """

    def __init__(self, times, positions, quaternions, source: str):
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        quaternions = np.asarray(quaternions, dtype=np.float64).reshape(-1, 4)
        if not len(times):
            raise RecordingError(f"{source}: no poses")
        if not len(times) == len(positions) == len(quaternions):
            raise RecordingError(
                f"{source}: {len(times)} times, {len(positions)} positions and {len(quaternions)} rotations"
            )
        order = np.argsort(times, kind="stable")
        times, positions, quaternions = times[order], positions[order], quaternions[order]
        last = np.append(times[1:] != times[:-1], True)  # of equal times, the one written last
        self.times, self.positions, self.quaternions = times[last], positions[last], quaternions[last]
        self.source = source

    def __len__(self) -> int:
        return len(self.times)

    def at(self, t: float, max_gap_s: float) -> np.ndarray | None:
        """The (4, 4) pose at time ``t``: between the two poses around it when both are within ``max_gap_s``,
        the nearest one when ``t`` is outside the track by at most ``max_gap_s``; None otherwise."""
        i = int(np.searchsorted(self.times, t))
        if i < len(self.times) and self.times[i] == t:
            return pose_matrix(self.positions[i], self.quaternions[i])
        if i == 0 or i == len(self.times):
            j = 0 if i == 0 else i - 1
            near = abs(self.times[j] - t) <= max_gap_s
            return pose_matrix(self.positions[j], self.quaternions[j]) if near else None
        t0, t1 = self.times[i - 1], self.times[i]
        if t - t0 > max_gap_s or t1 - t > max_gap_s:
            return None
        share = (t - t0) / (t1 - t0)
        position = (1 - share) * self.positions[i - 1] + share * self.positions[i]
        return pose_matrix(position, slerp(self.quaternions[i - 1], self.quaternions[i], share))
