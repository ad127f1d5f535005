"""A localisation as a ROS ``geometry_msgs/PoseWithCovarianceStamped`` (pure functions).

The position is the best candidate on the answered floor, z is ``floor * floor_height_m``, the
orientation is the yaw of its heading, and the covariance is the spread of the candidates that agree
on that floor around it (x, y, yaw); z gets the smallest variance, roll and pitch (never measured) the
configuration's unknown variance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from textinplace.api import Candidate
from textinplace.config import ServiceConfig
from textinplace.service.models import (
    Header,
    Point,
    Pose,
    PoseWithCovariance,
    PoseWithCovarianceStamped,
    Quaternion,
    Time,
)


def map_frame(building: str | None) -> str:
    """The map frame poses of ``building`` are in: ``BUILDING/map``, or ``map`` for a map without a building."""
    return "map" if building is None else f"{building}/map"


def yaw_quaternion(heading_deg: float | None) -> Quaternion:
    """The rotation about z by ``heading_deg`` (identity when unknown)."""
    if heading_deg is None:
        return Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    half = math.radians(heading_deg) / 2
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def spread_covariance(candidates: Sequence[Candidate], config: ServiceConfig) -> np.ndarray:
    """(6, 6) covariance over (x, y, z, roll, pitch, yaw) of ``candidates`` (agreeing, best first)
    around the first: second moments of the offsets plus the configured smallest variances."""
    anchor = candidates[0].pose
    offsets = np.array([[c.pose.x - anchor.x, c.pose.y - anchor.y] for c in candidates])
    floor_var = config.min_position_std_m**2
    covariance = np.zeros((6, 6))
    covariance[:2, :2] = offsets.T @ offsets / len(candidates) + floor_var * np.eye(2)
    covariance[2, 2] = floor_var
    covariance[3, 3] = covariance[4, 4] = config.unknown_variance
    headings = [c.pose.heading for c in candidates if c.pose.heading is not None]
    if anchor.heading is None:
        covariance[5, 5] = config.unknown_variance
    else:
        turns = np.radians(np.asarray(headings) - anchor.heading)
        wrapped = np.angle(np.exp(1j * turns))  # into (-pi, pi]
        covariance[5, 5] = float(np.mean(wrapped**2)) + math.radians(config.min_yaw_std_deg) ** 2
    return covariance


def pose_message(
    candidates: Sequence[Candidate], floor: int | None, stamp_s: float, config: ServiceConfig, frame_id: str = "map"
) -> PoseWithCovarianceStamped | None:
    """The pose block of an answer, in the map frame ``frame_id``; None without candidates. ``floor``
    None: the best candidate's floor."""
    if not candidates:
        return None
    floor = candidates[0].pose.floor if floor is None else floor
    agreeing = [c for c in candidates if c.pose.floor == floor] or list(candidates[:1])
    best = agreeing[0].pose
    sec = math.floor(stamp_s)
    return PoseWithCovarianceStamped(
        header=Header(stamp=Time(sec=sec, nanosec=min(999_999_999, round((stamp_s - sec) * 1e9))), frame_id=frame_id),
        pose=PoseWithCovariance(
            pose=Pose(
                position=Point(x=best.x, y=best.y, z=floor * config.floor_height_m),
                orientation=yaw_quaternion(best.heading),
            ),
            covariance=spread_covariance(agreeing, config).ravel().tolist(),
        ),
    )
