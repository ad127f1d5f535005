"""A pinhole camera shared by the renderer and the ground-truth projection.

World axes: x and y horizontal in metres, z up. The heading (yaw) is degrees counter-clockwise from +x;
camera axes are x right, y down, z forward; pixel (0, 0) is the top-left corner of the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NEAR_M = 0.1
FAR_M = 150.0


def _rotation_x(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rotation_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


@dataclass(frozen=True)
class Camera:
    """Where a view is taken from: ``position`` (x, y, z) metres, yaw/pitch/roll degrees (pitch > 0 looks up)."""

    position: tuple[float, float, float]
    yaw_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    width: int = 640
    height: int = 480
    hfov_deg: float = 90.0

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (320 for 640 px at 90 degrees)."""
        return self.width / 2 / np.tan(np.radians(self.hfov_deg) / 2)

    def rotation(self) -> np.ndarray:
        """World-to-camera rotation, (3, 3) float64: rows are the camera's right, down and forward axes."""
        yaw = np.radians(self.yaw_deg)
        forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        level = np.stack([right, [0.0, 0.0, -1.0], forward])
        return _rotation_z(self.roll_deg) @ _rotation_x(-self.pitch_deg) @ level

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """Camera coordinates (N, 3) of world ``points`` (N, 3)."""
        return (np.asarray(points, np.float64) - np.asarray(self.position)) @ self.rotation().T

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depths (N,) of world ``points`` (N, 3); valid where depth > NEAR_M."""
        cam = self.to_camera(points)
        depth = cam[:, 2]
        safe = np.where(depth > 1e-6, depth, 1e-6)
        pixels = self.focal_px * cam[:, :2] / safe[:, None] + [self.width / 2, self.height / 2]
        return pixels, depth

    def gl_matrix(self) -> np.ndarray:
        """Projection @ view for OpenGL (column vectors), (4, 4) float32 row-major."""
        view = np.eye(4)
        view[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ self.rotation()
        view[:3, 3] = -view[:3, :3] @ np.asarray(self.position)
        f = self.focal_px
        projection = np.zeros((4, 4))
        projection[0, 0] = 2 * f / self.width
        projection[1, 1] = 2 * f / self.height
        projection[2, 2] = (FAR_M + NEAR_M) / (NEAR_M - FAR_M)
        projection[2, 3] = 2 * FAR_M * NEAR_M / (NEAR_M - FAR_M)
        projection[3, 2] = -1.0
        return (projection @ view).astype(np.float32)
