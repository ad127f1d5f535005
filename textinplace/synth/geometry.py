"""Triangle meshes grouped by texture: quads, boxes and cylinders with per-vertex colour and emission."""

from __future__ import annotations

import numpy as np

VERTEX_FLOATS = 12
"""Floats per vertex: position 3, normal 3, texture uv 2, colour 3 (multiplies the texture), emission 1."""

Mesh = dict[str, np.ndarray]
"""Texture key -> vertices, float32 (N, VERTEX_FLOATS), three per triangle."""

UNIT_UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)


class MeshBuilder:
    """Collects triangles per texture key; :meth:`build` returns the :data:`Mesh`."""

    def __init__(self) -> None:
        self._parts: dict[str, list[np.ndarray]] = {}

    def _triangles(
        self,
        positions: np.ndarray,
        normals: np.ndarray,
        uvs: np.ndarray,
        colour: tuple[float, float, float],
        emission: float,
        texture: str,
    ) -> None:
        count = len(positions)
        block = np.empty((count, VERTEX_FLOATS), np.float32)
        block[:, 0:3] = positions
        block[:, 3:6] = normals
        block[:, 6:8] = uvs
        block[:, 8:11] = colour
        block[:, 11] = emission
        self._parts.setdefault(texture, []).append(block)

    def quad(
        self,
        corners: np.ndarray,
        texture: str = "white",
        colour: tuple[float, float, float] = (1.0, 1.0, 1.0),
        uv: np.ndarray = UNIT_UV,
        emission: float = 0.0,
    ) -> None:
        """A planar quad, ``corners`` (4, 3) top-left, top-right, bottom-right, bottom-left seen from its front."""
        corners = np.asarray(corners, np.float32)
        normal = np.cross(corners[3] - corners[0], corners[1] - corners[0])
        normal /= np.linalg.norm(normal)
        order = [0, 3, 2, 0, 2, 1]
        self._triangles(
            corners[order], np.tile(normal, (6, 1)), np.asarray(uv, np.float32)[order], colour, emission, texture
        )

    def box(
        self,
        centre: tuple[float, float, float],
        size: tuple[float, float, float],
        colour: tuple[float, float, float],
        yaw_deg: float = 0.0,
        texture: str = "white",
        emission: float = 0.0,
    ) -> None:
        """A box of ``size`` (x, y, z extents before the yaw) around ``centre``, bottom face left out."""
        hx, hy, hz = (s / 2 for s in size)
        c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
        rotation = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
        local = np.array(
            [
                [-hx, -hy, -hz],
                [hx, -hy, -hz],
                [hx, hy, -hz],
                [-hx, hy, -hz],
                [-hx, -hy, hz],
                [hx, -hy, hz],
                [hx, hy, hz],
                [-hx, hy, hz],
            ],
            np.float32,
        )
        p = local @ rotation.T + np.asarray(centre, np.float32)
        faces = ((4, 5, 1, 0), (5, 6, 2, 1), (6, 7, 3, 2), (7, 4, 0, 3), (7, 6, 5, 4))
        for face in faces:
            self.quad(p[list(face)], texture, colour, emission=emission)

    def cylinder(
        self,
        centre_xy: tuple[float, float],
        z_range: tuple[float, float],
        radius: float,
        colour: tuple[float, float, float],
        sides: int = 12,
    ) -> None:
        """An upright cylinder with a top cap, ``sides`` flat faces with smooth normals."""
        angles = np.linspace(0, 2 * np.pi, sides + 1, dtype=np.float32)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        cx, cy = centre_xy
        z0, z1 = z_range
        base = np.array([cx, cy, 0], np.float32)
        bottom = base + radius * ring + [0, 0, z0]
        top = base + radius * ring + [0, 0, z1]
        positions, normals = [], []
        for i in range(sides):
            positions += [top[i], bottom[i], bottom[i + 1], top[i], bottom[i + 1], top[i + 1]]
            normals += [ring[i], ring[i], ring[i + 1], ring[i], ring[i + 1], ring[i + 1]]
        centre_top = base + [0, 0, z1]
        for i in range(sides):
            positions += [centre_top, top[i], top[i + 1]]
            normals += [[0, 0, 1]] * 3
        positions_array = np.asarray(positions, np.float32)
        self._triangles(
            positions_array,
            np.asarray(normals, np.float32),
            np.zeros((len(positions), 2), np.float32),
            colour,
            0.0,
            "white",
        )

    def build(self) -> Mesh:
        """The triangles collected so far, one float32 (N, 12) array per texture key."""
        return {key: np.concatenate(parts) for key, parts in self._parts.items()}
