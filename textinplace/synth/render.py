"""Headless rasteriser: moderngl on a standalone EGL context (Mesa llvmpipe on a CPU).

Textured, vertex-coloured triangles lit by the nearest point lights (diffuse with distance falloff, an
ambient term and emission), drawn with MSAA and read back as RGB uint8 images.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from textinplace.synth.camera import Camera
from textinplace.synth.geometry import VERTEX_FLOATS, Mesh

MAX_LIGHTS = 8

VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
in vec3 in_position;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_colour;
in float in_emission;
out vec3 v_position;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_colour;
out float v_emission;
void main() {
    gl_Position = mvp * vec4(in_position, 1.0);
    v_position = in_position;
    v_normal = in_normal;
    v_uv = in_uv;
    v_colour = in_colour;
    v_emission = in_emission;
}
"""

FRAGMENT_SHADER = f"""
#version 330
uniform sampler2D albedo_map;
uniform vec3 light_position[{MAX_LIGHTS}];
uniform vec3 light_colour[{MAX_LIGHTS}];
uniform int light_count;
uniform vec3 ambient;
uniform float falloff;
in vec3 v_position;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_colour;
in float v_emission;
out vec4 f_colour;
void main() {{
    vec3 albedo = texture(albedo_map, v_uv).rgb * v_colour;
    vec3 normal = normalize(v_normal);
    vec3 light = ambient + vec3(v_emission);
    for (int i = 0; i < light_count; ++i) {{
        vec3 to_light = light_position[i] - v_position;
        float distance2 = dot(to_light, to_light);
        float facing = max(dot(normal, to_light * inversesqrt(distance2)), 0.0);
        light += light_colour[i] * facing / (1.0 + falloff * distance2);
    }}
    f_colour = vec4(albedo * light, 1.0);
}}
"""


class RenderUnavailable(RuntimeError):
    """No OpenGL context could be created (no EGL library, no Mesa driver)."""


@dataclass(frozen=True)
class Lighting:
    """Point lights (positions and RGB intensities, (L, 3) float each), ambient RGB and distance falloff."""

    positions: np.ndarray
    colours: np.ndarray
    ambient: tuple[float, float, float]
    falloff: float = 0.08


@dataclass(frozen=True)
class Texture:
    """A texture to upload: ``pixels`` HxWx3 uint8; ``repeat`` tiles it (surfaces), else clamps it (signs)."""

    pixels: np.ndarray
    repeat: bool = False


class Renderer:
    """Renders :data:`Mesh` scenes to ``size`` (width, height) RGB images with ``samples``-times MSAA.

    Raises:
        RenderUnavailable: when no EGL context can be created; the message says what to install.
    """

    def __init__(self, size: tuple[int, int] = (640, 480), samples: int = 4) -> None:
        try:
            import moderngl

            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as error:  # ImportError, or moderngl's plain Exception when EGL is missing
            raise RenderUnavailable(
                f"no headless OpenGL context ({error}); install moderngl, and libegl1 libegl-mesa0 "
                "libgl1-mesa-dri (Debian/Ubuntu) so it can use Mesa's EGL"
            ) from error
        self.size = size
        samples = min(samples, self.ctx.max_samples)
        self.program = self.ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        self.target = self.ctx.simple_framebuffer(size, samples=samples)
        self.resolved = self.ctx.simple_framebuffer(size) if samples > 1 else self.target
        self.textures: dict[str, object] = {}
        self.static: list[tuple[str, object, object]] = []
        self.dynamic: list[tuple[str, object, object]] = []

    def _upload(self, mesh: Mesh) -> list[tuple[str, object, object]]:
        batches = []
        for key in sorted(mesh):
            if key not in self.textures:
                raise KeyError(f"mesh uses texture '{key}' that was not loaded")
            vertices = np.ascontiguousarray(mesh[key], np.float32)
            assert vertices.shape[1] == VERTEX_FLOATS
            buffer = self.ctx.buffer(vertices.tobytes())
            vao = self.ctx.vertex_array(
                self.program,
                [(buffer, "3f 3f 2f 3f 1f", "in_position", "in_normal", "in_uv", "in_colour", "in_emission")],
            )
            batches.append((key, buffer, vao))
        return batches

    @staticmethod
    def _release(batches: list[tuple[str, object, object]]) -> None:
        for _, buffer, vao in batches:
            vao.release()
            buffer.release()

    def load_scene(self, mesh: Mesh, textures: dict[str, Texture]) -> None:
        """Replace the static scene: ``textures`` by key, and ``mesh`` drawn with them."""
        import moderngl

        self._release(self.static)
        self._release(self.dynamic)
        self.static, self.dynamic = [], []
        for texture in self.textures.values():
            texture.release()
        self.textures = {}
        for key, texture in textures.items():
            height, width = texture.pixels.shape[:2]
            gl_texture = self.ctx.texture(
                (width, height), 3, np.ascontiguousarray(texture.pixels, np.uint8).tobytes(), alignment=1
            )
            gl_texture.repeat_x = gl_texture.repeat_y = texture.repeat
            gl_texture.build_mipmaps()
            gl_texture.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            self.textures[key] = gl_texture
        self.static = self._upload(mesh)

    def set_dynamic(self, mesh: Mesh) -> None:
        """Replace the movable part of the scene (people, clutter, light panels) drawn with loaded textures."""
        self._release(self.dynamic)
        self.dynamic = self._upload(mesh)

    def render(self, camera: Camera, lighting: Lighting) -> np.ndarray:
        """The view from ``camera``: (height, width, 3) uint8 RGB, row 0 at the top.

        Only the ``MAX_LIGHTS`` lights nearest the camera shine.
        """
        import moderngl

        distances = np.linalg.norm(lighting.positions - np.asarray(camera.position), axis=1)
        nearest = np.argsort(distances, kind="stable")[:MAX_LIGHTS]
        positions = np.zeros((MAX_LIGHTS, 3), np.float32)
        colours = np.zeros((MAX_LIGHTS, 3), np.float32)
        positions[: len(nearest)] = lighting.positions[nearest]
        colours[: len(nearest)] = lighting.colours[nearest]
        self.program["mvp"].write(camera.gl_matrix().T.tobytes())
        self.program["light_position"].write(positions.tobytes())
        self.program["light_colour"].write(colours.tobytes())
        self.program["light_count"].value = len(nearest)
        self.program["ambient"].value = tuple(float(a) for a in lighting.ambient)
        self.program["falloff"].value = float(lighting.falloff)
        self.target.use()
        self.target.clear(0.0, 0.0, 0.0, 1.0)
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        for key, _, vao in self.static + self.dynamic:
            self.textures[key].use(0)
            vao.render(moderngl.TRIANGLES)
        if self.resolved is not self.target:
            self.ctx.copy_framebuffer(self.resolved, self.target)
        data = self.resolved.read(components=3, alignment=1)
        width, height = self.size
        return np.frombuffer(data, np.uint8).reshape(height, width, 3)[::-1].copy()

    def close(self) -> None:
        """Free the GL objects and the context."""
        self._release(self.static)
        self._release(self.dynamic)
        for texture in self.textures.values():
            texture.release()
        self.ctx.release()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
