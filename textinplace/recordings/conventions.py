"""Pose conventions, each difference one pure function.

The readers turn every format's poses into one: a (4, 4) camera-to-world matrix whose camera axes are
OpenCV's (x right, y down, z forward) in a world with z up (ROS REP 103, metres). Quaternions inside
the package are (x, y, z, w), as ROS and scipy write them. A camera's heading is the yaw of its
forward axis in the world, degrees counter-clockwise from +x, in [0, 360) (the layout's heading).

| format | given | made the package's pose by |
|---|---|---|
| ROS body pose (Odometry, PoseStamped, tf to ``base_link``) | body-to-world, x ahead, z up | :func:`body_to_optical` |
| ROS ``*_optical_frame`` (tf) | camera-to-world, OpenCV axes | nothing |
| TUM ``timestamp tx ty tz qx qy qz qw`` | camera-to-world, OpenCV axes, xyzw | nothing |
| COLMAP ``images.txt`` | world-to-camera, wxyz | :func:`wxyz_to_xyzw`, :func:`invert_pose` |
| nerfstudio ``transforms.json`` | camera-to-world, OpenGL axes | :func:`opengl_to_opencv` |
| ARKit (Stray Scanner, Record3D) | camera-to-world, OpenGL axes, y up | :func:`opengl_to_opencv`, ``world_to_z_up`` |
"""

from __future__ import annotations

import math

import numpy as np

# columns: the optical frame's x, y, z axes in the body frame (x forward, y left, z up)
BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# OpenGL camera (x right, y up, z backward) -> OpenCV camera (x right, y down, z forward)
GL_TO_CV = np.diag([1.0, -1.0, -1.0])
# a world whose up axis is the key -> a z-up world; "y": ARKit (y against gravity) -> (x, -z, y);
# "-y": a reconstruction whose cameras' y (down) was mostly along gravity (COLMAP) -> (x, z, -y)
TO_Z_UP = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "-y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}


def _check_pose(pose: np.ndarray, name: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{name}: expected a (4, 4) pose matrix, got shape {pose.shape}")
    return pose


def _check_quaternion(q: np.ndarray, name: str = "quaternion") -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected 4 components, got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-9) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name}: {q.tolist()} is not a rotation (zero or not finite)")
    return q / norm


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions scalar-first (COLMAP, Eigen's constructor) -> scalar-last (ROS, scipy)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """The (3, 3) rotation of a unit (x, y, z, w) quaternion (normalised here).

    Raises:
        ValueError: not 4 components, zero or not finite.
    """
    x, y, z, w = _check_quaternion(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(position: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from a (3,) translation and an (x, y, z, w) quaternion."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_matrix(q)
    pose[:3, 3] = np.asarray(position, dtype=np.float64)
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """The inverse of a (4, 4) rigid transform: world-to-camera (COLMAP) <-> camera-to-world."""
    pose = _check_pose(pose, "pose")
    inverse = np.eye(4)
    inverse[:3, :3] = pose[:3, :3].T
    inverse[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inverse


def opengl_to_opencv(camera_to_world: np.ndarray) -> np.ndarray:
    """A (4, 4) camera-to-world with OpenGL camera axes (nerfstudio, ARKit: y up, looking along -z) as
    OpenCV camera axes (y down, looking along +z); the camera's position is unchanged."""
    pose = _check_pose(camera_to_world, "camera_to_world").copy()
    pose[:3, :3] = pose[:3, :3] @ GL_TO_CV
    return pose


def body_to_optical(body_to_world: np.ndarray) -> np.ndarray:
    """A ROS body pose (x forward, y left, z up) as the pose of a camera looking forward along the body's
    x axis with OpenCV axes (REP 103's ``*_optical_frame``)."""
    pose = _check_pose(body_to_world, "body_to_world").copy()
    pose[:3, :3] = pose[:3, :3] @ BODY_TO_OPTICAL
    return pose


def world_to_z_up(camera_to_world: np.ndarray, up: str) -> np.ndarray:
    """A (4, 4) camera-to-world in a world whose up axis is ``up`` (``z``, ``y`` as ARKit's, ``-y``)
    expressed in a z-up world (positions turn with it).

    Raises:
        ValueError: another ``up``.
    """
    pose = _check_pose(camera_to_world, "camera_to_world")
    if up not in TO_Z_UP:
        raise ValueError(f"world up axis {up!r}: choose one of {', '.join(TO_Z_UP)}")
    turn = np.eye(4)
    turn[:3, :3] = TO_Z_UP[up]
    return turn @ pose


def heading_deg(camera_to_world: np.ndarray, offset_deg: float = 0.0) -> float:
    """The yaw of an OpenCV camera's forward axis (z) in a z-up world plus ``offset_deg``: degrees
    counter-clockwise from +x in [0, 360). A camera looking straight up or down has heading 0 + offset."""
    forward = _check_pose(camera_to_world, "camera_to_world")[:3, 2]
    if math.hypot(forward[0], forward[1]) < 1e-9:
        return offset_deg % 360.0
    return (math.degrees(math.atan2(forward[1], forward[0])) + offset_deg) % 360.0


def slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    """The (x, y, z, w) rotation a share ``t`` in [0, 1] of the way from ``q0`` to ``q1`` (shorter arc)."""
    q0, q1 = _check_quaternion(q0, "q0"), _check_quaternion(q1, "q1")
    dot = float(q0 @ q1)
    if dot < 0.0:  # q and -q are one rotation: take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly equal: linear is exact enough and stable
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    angle = math.acos(dot)
    return (math.sin((1 - t) * angle) * q0 + math.sin(t * angle) * q1) / math.sin(angle)
