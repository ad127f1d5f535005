"""Render a synthetic Maze-with-Text-like dataset: per floor a database run and a query run.

At every keyframe of a run four 90-degree views are rendered (path heading + a random yaw + 0, 90, 180,
270 degrees), as the paper cuts its 360-degree captures. The query run walks other lines (a lateral
offset, other keyframes) at another "time": other lighting and exposure, moved people and clutter,
camera tilt, blur, noise and stronger JPEG compression. The database keeps every view; the queries are
the views where text is found. Output, in the evaluation layout::

    OUT/database/@x@y@floor@heading@name@.jpg   OUT/queries/...   OUT/gts/<side>/<stem>.txt (ICDAR 2015)
    OUT/counts.csv   OUT/meta.json

With ``config.trajectory`` the query run is walked instead (:mod:`textinplace.synth.walks`): one forward
view per frame; the query candidates that show text go to ``OUT/queries/``, every other frame to
``OUT/stream/``; ``OUT/streams.csv`` lists each query's preceding frames and ``OUT/walks.csv`` every frame
of every walk in time order.
"""

from __future__ import annotations

import csv
import json
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from textinplace.datasets.importers import earlier_frames
from textinplace.datasets.layout import STREAMS_FILE, Pose, format_name, write_streams
from textinplace.synth.building import FloorScene, Layout, build_floor, make_layout
from textinplace.synth.camera import Camera
from textinplace.synth.config import ADDED_FIELDS, GENERATOR_VERSION, SynthConfig, resolve_config
from textinplace.synth.geometry import Mesh, MeshBuilder
from textinplace.synth.groundtruth import Box, has_legible_text, icdar_lines, visible_texts
from textinplace.synth.render import Lighting, Renderer
from textinplace.synth.textures import string_seed
from textinplace.synth.walks import WalkFrame, plan_walks

SIDES = ("database", "queries")
WALKED_SIDES = ("database", "queries", "stream")
COUNT_COLUMNS = ("database", "query_candidates", "queries")
VIEW_OFFSETS_DEG = (0.0, 90.0, 180.0, 270.0)
SKIN = ((0.93, 0.76, 0.62), (0.78, 0.57, 0.42), (0.55, 0.38, 0.26), (0.36, 0.25, 0.18))


@dataclass(frozen=True)
class Keyframe:
    """A capture point: position (x, y) metres, the path's heading and the capture's yaw offset (degrees)."""

    x: float
    y: float
    path_heading_deg: float
    yaw_offset_deg: float
    height_m: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0

    def cameras(self, config: SynthConfig) -> list[Camera]:
        """The four perspective views of this keyframe."""
        width, height = config.image_size
        return [
            Camera(
                (self.x, self.y, self.height_m),
                (self.path_heading_deg + self.yaw_offset_deg + offset) % 360.0,
                self.pitch_deg,
                self.roll_deg,
                width,
                height,
                config.hfov_deg,
            )
            for offset in VIEW_OFFSETS_DEG
        ]


@dataclass(frozen=True)
class RunPlan:
    """One run over one floor: its keyframes, movable objects (mesh and occluding boxes) and lights."""

    floor: int
    side: str
    keyframes: tuple[Keyframe, ...]
    dynamic: Mesh
    boxes: tuple[Box, ...]
    lighting: Lighting


def plan_keyframes(layout: Layout, config: SynthConfig, side: str, rng: np.random.Generator) -> list[Keyframe]:
    """Capture points along the layout's paths: the database on the centre lines, the queries shifted."""
    query = side == "queries"
    spacing = config.query_spacing_m if query else config.database_spacing_m
    tilt = config.query_tilt_jitter_deg if query else config.database_tilt_jitter_deg
    keyframes = []
    for start, end in layout.paths:
        direction = np.subtract(end, start)
        span = float(np.linalg.norm(direction))
        unit = direction / span
        lateral = np.array([-unit[1], unit[0]])
        heading = float(np.degrees(np.arctan2(unit[1], unit[0])))
        phase = rng.uniform(0.0, spacing) if query else spacing / 2
        offset = (rng.choice([-1.0, 1.0]) * rng.uniform(*config.query_offset_m)) if query else 0.0
        for s in np.arange(phase, span + 1e-9, spacing):
            jitter = rng.uniform(-0.1, 0.1) if query else 0.0
            for shift in (offset + jitter, 0.6 * offset, 0.3 * np.sign(offset)):
                x, y = np.asarray(start) + unit * s + lateral * shift
                if layout.walkable(x, y, config.wall_clearance_m):
                    break
            else:
                continue
            keyframes.append(
                Keyframe(
                    x=float(x),
                    y=float(y),
                    path_heading_deg=heading,
                    yaw_offset_deg=float(rng.uniform(-45.0, 45.0)),
                    height_m=config.camera_height_m
                    + (rng.uniform(-1, 1) * config.query_height_jitter_m if query else 0.0),
                    pitch_deg=float(rng.uniform(-1, 1) * tilt) if query or tilt else 0.0,
                    roll_deg=float(rng.uniform(-1, 1) * tilt) if query or tilt else 0.0,
                )
            )
    return keyframes


def _far_from(point: np.ndarray, others: np.ndarray, distance: float) -> bool:
    return len(others) == 0 or float(np.min(np.linalg.norm(others - point, axis=1))) >= distance


def _person(builder: MeshBuilder, x: float, y: float, rng: np.random.Generator) -> Box:
    """A standing person of cylinders: legs, torso and head; returns the box that bounds it."""
    height = rng.uniform(1.55, 1.9)
    radius = rng.uniform(0.17, 0.22)
    shirt = tuple(float(c) for c in rng.uniform(0.1, 0.9, 3))
    trousers = tuple(float(c) for c in rng.uniform(0.05, 0.4, 3))
    skin = SKIN[int(rng.integers(len(SKIN)))]
    builder.cylinder((x, y), (0.0, 0.47 * height), 0.8 * radius, trousers, sides=10)
    builder.cylinder((x, y), (0.47 * height, 0.83 * height), radius, shirt, sides=10)
    builder.cylinder((x, y), (0.85 * height, height), 0.1, skin, sides=8)
    return Box((x - radius, y - radius, 0.0), (x + radius, y + radius, height))


def _clutter(builder: MeshBuilder, layout: Layout, rng: np.random.Generator, avoid: np.ndarray) -> Box | None:
    """A box, bin, cart, chair or plant against a random wall; None when the spot drawn is not free."""
    walls = [w for w in layout.walls if w.zone in ("corridor", "lobby", "end")]
    wall = walls[int(rng.integers(len(walls)))]
    kind = str(rng.choice(["box", "bin", "cart", "chair", "plant"]))
    size = {
        "box": (rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.6)),
        "bin": (0.4, 0.4, rng.uniform(0.5, 0.8)),
        "cart": (0.9, 0.5, 0.9),
        "chair": (0.45, 0.45, 0.9),
        "plant": (0.4, 0.4, rng.uniform(0.8, 1.3)),
    }[kind]
    if wall.length < size[0] + 0.4:
        return None
    x, y = wall.point(rng.uniform(size[0] / 2 + 0.2, wall.length - size[0] / 2 - 0.2), size[1] / 2 + 0.05)
    if not layout.walkable(x, y, max(size[:2]) / 2) or not _far_from(np.array([x, y]), avoid, 0.7 + size[0] / 2):
        return None
    yaw = float(np.degrees(np.arctan2(wall.tangent[1], wall.tangent[0])) + rng.uniform(-10, 10))
    if kind == "box":
        builder.box((x, y, size[2] / 2), size, (0.62, 0.47, 0.3), yaw_deg=yaw)
    elif kind == "bin":
        builder.cylinder((x, y), (0.0, size[2]), 0.2, tuple(float(c) for c in rng.uniform(0.15, 0.6, 3)))
    elif kind == "cart":
        builder.box((x, y, 0.45), (0.9, 0.5, 0.08), (0.6, 0.6, 0.62), yaw_deg=yaw)
        builder.box((x, y, 0.85), (0.9, 0.5, 0.08), (0.6, 0.6, 0.62), yaw_deg=yaw)
        builder.box((x, y, 0.2), (0.85, 0.45, 0.4), (0.3, 0.3, 0.35), yaw_deg=yaw)
    elif kind == "chair":
        colour = tuple(float(c) for c in rng.uniform(0.1, 0.7, 3))
        builder.box((x, y, 0.22), (0.4, 0.4, 0.44), (0.2, 0.2, 0.2), yaw_deg=yaw)
        builder.box((x, y, 0.47), (0.45, 0.45, 0.06), colour, yaw_deg=yaw)
        back = wall.point(float(np.dot(np.subtract([x, y], wall.start), wall.tangent)), 0.05 + 0.03)
        builder.box((back[0], back[1], 0.7), (0.45, 0.06, 0.45), colour, yaw_deg=yaw)
    else:
        builder.cylinder((x, y), (0.0, 0.35), 0.18, (0.45, 0.25, 0.15))
        builder.box(
            (x, y, 0.35 + (size[2] - 0.35) / 2), (0.45, 0.45, size[2] - 0.35), (0.2, 0.5, 0.2), yaw_deg=yaw + 45
        )
    half = max(size[:2]) / 2
    return Box((x - half, y - half, 0.0), (x + half, y + half, size[2]))


def plan_run(
    layout: Layout, config: SynthConfig, floor: int, side: str, seed: int, walked: np.ndarray | None = None
) -> RunPlan:
    """Keyframes, people, clutter and lighting of one run; the same for the same seed, floor and side.

    ``walked`` (F, 2): the positions of the walk frames on this floor when the run is walked; the run then
    has no keyframes, and people stand ``config.trajectory.people_clearance_m`` clear of the frames.
    """
    rng = np.random.default_rng(string_seed("run", seed, floor, side))
    if walked is None:
        keyframes = plan_keyframes(layout, config, side, rng)
        positions = np.array([[k.x, k.y] for k in keyframes]).reshape(-1, 2)
        clearance = 1.2
    else:
        keyframes, positions, clearance = [], walked, config.trajectory.people_clearance_m
    builder = MeshBuilder()
    boxes: list[Box] = []
    path_length = sum(float(np.linalg.norm(np.subtract(b, a))) for a, b in layout.paths)
    people: list[np.ndarray] = []
    for _ in range(int(rng.poisson(config.people_per_10m * path_length / 10))):
        for _attempt in range(20):
            start, end = layout.paths[int(rng.integers(len(layout.paths)))]
            point = np.add(start, np.subtract(end, start) * rng.uniform())
            point = point + rng.uniform(-1, 1, 2) * (layout.corridor_width_m / 2 - 0.35)
            if (
                layout.walkable(*point, 0.3)
                and _far_from(point, positions, clearance)
                and _far_from(point, np.array(people).reshape(-1, 2), 0.7)
            ):
                people.append(point)
                boxes.append(_person(builder, float(point[0]), float(point[1]), rng))
                break
    for _ in range(int(rng.poisson(config.clutter_per_10m * path_length / 10))):
        box = _clutter(builder, layout, rng, positions)
        if box is not None:
            boxes.append(box)
    lighting = _run_lighting(layout, config, side, rng, builder)
    return RunPlan(floor, side, tuple(keyframes), builder.build(), tuple(boxes), lighting)


def _run_lighting(
    layout: Layout, config: SynthConfig, side: str, rng: np.random.Generator, builder: MeshBuilder
) -> Lighting:
    """The run's lights (some off, tinted and dimmed for the queries) and their ceiling panels."""
    count = len(layout.lights)
    if side == "queries":
        tint = 1.0 + rng.uniform(-1.0, 1.0) * np.array([0.05, 0.0, -0.15])  # warm (> 0) or cool
        scale = rng.uniform(*config.query_light_scale)
        on = rng.random(count) >= config.query_lights_off
        ambient = tuple(float(a) for a in rng.uniform(0.18, 0.32) * tint)
    else:
        tint, scale, on, ambient = np.array([1.0, 0.98, 0.94]), 1.0, np.ones(count, bool), (0.26, 0.26, 0.25)
        if tuple(config.database_light_scale) != (1.0, 1.0):  # no draw by default: the output stays as it was
            scale = rng.uniform(*config.database_light_scale)
            ambient = tuple(float(a * scale) for a in ambient)
    z = layout.ceiling_m - 0.01
    for (x, y, _), lit in zip(layout.lights, on):
        corners = [[x - 0.6, y - 0.15, z], [x + 0.6, y - 0.15, z], [x + 0.6, y + 0.15, z], [x - 0.6, y + 0.15, z]]
        builder.quad(corners, "white", (1.0, 1.0, 1.0), emission=1.6 if lit else 0.15)
    colours = np.where(on[:, None], 0.42 * scale * tint[None, :], 0.0).astype(np.float32)
    return Lighting(layout.lights[on], colours[on], ambient)


def degrade(image: np.ndarray, side: str, config: SynthConfig, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Camera effects on a rendered view (H, W, 3) uint8 RGB: the image after them and its JPEG quality."""
    picture = image.astype(np.float32)
    if side == "queries":
        picture *= rng.uniform(*config.query_exposure)
        picture = 255.0 * (np.clip(picture, 0, 255) / 255.0) ** rng.uniform(0.85, 1.15)
        sigma = rng.uniform(*config.query_blur_sigma_px)
        if sigma > 0.3:
            picture = cv2.GaussianBlur(picture, (0, 0), sigma)
        noise = rng.uniform(*config.query_noise_sigma)
        quality = int(rng.integers(config.query_jpeg_quality[0], config.query_jpeg_quality[1] + 1))
    else:  # the database's effects are neutral by default, and then nothing is drawn for them
        if tuple(config.database_exposure) != (1.0, 1.0):
            picture *= rng.uniform(*config.database_exposure)
        if config.database_blur_sigma_px[1] > 0:
            sigma = rng.uniform(*config.database_blur_sigma_px)
            if sigma > 0.3:
                picture = cv2.GaussianBlur(picture, (0, 0), sigma)
        noise, quality = config.database_noise_sigma, config.database_jpeg_quality
    picture += rng.standard_normal(picture.shape, dtype=np.float32) * noise
    return np.clip(picture + 0.5, 0, 255).astype(np.uint8), quality


def _save_jpeg(path: Path, image: np.ndarray, quality: int) -> None:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise OSError(f"could not encode {path}")
    path.write_bytes(data.tobytes())


def counts_table(counts: dict) -> str:
    """The per-floor counts as a text table (like the paper's Table I)."""
    keys = [k for k in (*COUNT_COLUMNS, "stream") if k in counts["total"]]
    rows = [(str(f), *(c[k] for k in keys)) for f, c in counts["per_floor"].items()]
    rows.append(("total", *(counts["total"][k] for k in keys)))
    titles = {"query_candidates": "query candidates", "queries": "queries kept", "stream": "stream frames"}
    header = ("floor", *(titles.get(k, k) for k in keys))
    widths = [max(len(header[i]), *(len(str(r[i])) for r in rows)) for i in range(len(header))]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths))]
    lines += ["  ".join(str(v).rjust(w) for v, w in zip(row, widths)) for row in rows]
    return "\n".join(lines)


def _finish(partial: Path, out_dir: Path) -> None:
    """Move the finished dataset into place, replacing an older one only after the new one is complete."""
    if out_dir.exists():
        old = out_dir.with_name(f".{out_dir.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        out_dir.rename(old)
        partial.rename(out_dir)
        shutil.rmtree(old)
    else:
        partial.rename(out_dir)


@dataclass(frozen=True)
class _Session:
    """What every run of a dataset is rendered with: the renderer, the building's walls (W, 2, 2), the
    settings, the query selection, the output folder and the progress bar."""

    renderer: Renderer
    walls: np.ndarray
    config: SynthConfig
    seed: int
    has_text: Callable[[np.ndarray], bool] | None
    folder: Path
    bar: tqdm


def _render_run(session: _Session, scene: FloorScene, plan: RunPlan) -> tuple[int, int]:
    """Render, select and save the views of one run into ``session.folder``; returns (views rendered, views kept)."""
    config = session.config
    session.renderer.set_dynamic(plan.dynamic)
    short = "db" if plan.side == "database" else "q"
    rendered = kept = 0
    for k, keyframe in enumerate(plan.keyframes):
        for v, camera in enumerate(keyframe.cameras(config)):
            rng = np.random.default_rng(string_seed("view", session.seed, plan.floor, plan.side, k, v))
            image, quality = degrade(session.renderer.render(camera, plan.lighting), plan.side, config, rng)
            texts = visible_texts(camera, scene.words, session.walls, list(plan.boxes), config)
            rendered += 1
            session.bar.update()
            if plan.side == "queries" and not _shows_text(image, texts, session.has_text, config):
                continue
            kept += 1
            name = f"f{plan.floor}_{short}_{k:04d}_{v}"
            _save_view(
                session.folder, plan.side, keyframe.x, keyframe.y, plan.floor, camera, name, image, quality, texts
            )
    return rendered, kept


def _shows_text(
    image: np.ndarray, texts: list, has_text: Callable[[np.ndarray], bool] | None, config: SynthConfig
) -> bool:
    """The query selection: ``has_text(image)``, or without it a legible ground-truth word."""
    return has_text(image) if has_text else has_legible_text(texts, config.query_text_px)


def _save_view(
    folder: Path,
    side: str,
    x: float,
    y: float,
    floor: int,
    camera: Camera,
    name: str,
    image: np.ndarray,
    quality: int,
    texts: list,
) -> str:
    """Save a view as ``folder/side/@x@y@floor@heading@name@.jpg`` with its ground truth; returns the file name."""
    pose = Pose(round(x, 2), round(y, 2), floor, round(camera.yaw_deg, 1) % 360.0)
    file_name = format_name(pose, name)
    _save_jpeg(folder / side / file_name, image, quality)
    (folder / "gts" / side / f"{Path(file_name).stem}.txt").write_text(icdar_lines(texts))
    return file_name


def _render_walked(
    session: _Session, scene: FloorScene, plan: RunPlan, frames: list[WalkFrame]
) -> dict[tuple[int, int], str]:
    """Render the walk ``frames`` on this floor: query candidates that pass the query selection into
    ``queries/``, every other frame into ``stream/``; returns (walk, index) -> "side/file name"."""
    config = session.config
    session.renderer.set_dynamic(plan.dynamic)
    files = {}
    for frame in frames:
        camera = frame.camera(config)
        rng = np.random.default_rng(string_seed("frame", session.seed, frame.walk, frame.index))
        image, quality = degrade(session.renderer.render(camera, plan.lighting), "queries", config, rng)
        texts = visible_texts(camera, scene.words, session.walls, list(plan.boxes), config)
        session.bar.update()
        query = frame.candidate and (
            not config.trajectory.query_needs_text or _shows_text(image, texts, session.has_text, config)
        )
        side = "queries" if query else "stream"
        name = _save_view(
            session.folder, side, frame.x, frame.y, frame.floor, camera, frame.name, image, quality, texts
        )
        files[(frame.walk, frame.index)] = f"{side}/{name}"
    return files


WALKS_FILE = "walks.csv"


def _write_walks(folder: Path, walks: list[list[WalkFrame]], files: dict[tuple[int, int], str], length: int) -> None:
    """``walks.csv`` (every frame in time order: walk, index, seconds since the walk began, "side/file
    name") and ``streams.csv`` (each query's ``length`` preceding frames, :func:`write_walk_streams`)."""
    with open(folder / WALKS_FILE, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["walk", "index", "seconds", "file"])
        for walk in walks:
            writer.writerows([f.walk, f.index, f.seconds, files[(f.walk, f.index)]] for f in walk)
    write_walk_streams(folder, length)


def write_walk_streams(folder: str | Path, length: int | None, out: str | Path | None = None) -> Path:
    """Each query's stream from a rendered building's ``walks.csv``: its walk's ``length`` preceding
    frames, or with None every earlier frame (the walk so far); written to ``out`` (default
    ``folder/streams.csv``), which is returned.

    Raises:
        FileNotFoundError: ``folder`` was not rendered with trajectories (no walks.csv).
    """
    folder = Path(folder)
    if not (folder / WALKS_FILE).is_file():
        raise FileNotFoundError(f"{folder / WALKS_FILE}: no walks; render the building with --trajectories")
    walks: dict[str, list[dict]] = {}
    with open(folder / WALKS_FILE, newline="") as handle:
        for row in csv.DictReader(handle):
            walks.setdefault(row["walk"], []).append(row)
    streams = []
    for frames in walks.values():
        for index, frame in enumerate(frames):
            side, name = frame["file"].split("/", 1)
            if side == "queries":
                before = [frames[i] for i in earlier_frames(index, length) if i >= 0]
                seconds = [round(float(frame["seconds"]) - float(b["seconds"]), 3) for b in before]
                streams.append((name, [b["file"].split("/", 1)[1] for b in before], seconds))
    out = Path(out) if out else folder / STREAMS_FILE
    write_streams(out, sorted(streams))
    return out


def generate(
    out_dir: str | Path,
    preset: str | SynthConfig = "tiny",
    seed: int = 0,
    has_text: Callable[[np.ndarray], bool] | None = None,
    progress: bool = True,
    overwrite: bool = False,
    queries: bool = True,
) -> dict:
    """Render the dataset of ``preset`` and ``seed`` into ``out_dir``; returns the counts.

    The dataset is written to a hidden sibling folder and renamed into place when complete, so an
    interrupted run leaves no half dataset. ``has_text`` (RGB uint8 (H, W, 3) -> bool) selects the queries;
    None keeps the views whose ground truth holds a legible word of at least ``config.query_text_px``.
    Returns ``{"per_floor": {floor: {"database", "query_candidates", "queries"}}, "total": {...}}``; with
    ``config.trajectory`` each also counts the ``"stream"`` frames (the walk frames that are not queries).
    ``queries=False`` renders the database run only (a training set: no queries/, no ``has_text`` pass);
    its views are the same bytes as with the query run, which draws from its own generators.

    Raises:
        FileExistsError: ``out_dir`` holds files and ``overwrite`` is False.
        RenderUnavailable: no headless OpenGL context.
        ValueError: a :class:`TrajectoryConfig` value that cannot make walks, or walks without queries.
    """
    config = resolve_config(preset)
    if config.trajectory and not queries:
        raise ValueError("walks are the query run: queries=False cannot render them")
    run_sides = SIDES if queries else SIDES[:1]
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise FileExistsError(f"{out_dir} is not empty; pass overwrite=True or choose another folder")
    layout = make_layout(config, seed)
    floors = list(range(config.first_floor, config.first_floor + config.floors))
    walks = plan_walks(layout, config, seed) if config.trajectory else []
    walked = {f: [frame for walk in walks for frame in walk if frame.floor == f] for f in floors}
    plans = {
        (f, side): plan_run(layout, config, f, side, seed, _walked_positions(walked[f], side) if walks else None)
        for f in floors
        for side in run_sides
    }
    total_views = sum(len(p.keyframes) * len(VIEW_OFFSETS_DEG) for p in plans.values()) + sum(map(len, walks))

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    partial = out_dir.with_name(f".{out_dir.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    for side in WALKED_SIDES if walks else run_sides:
        (partial / side).mkdir(parents=True)
        (partial / "gts" / side).mkdir(parents=True)
    files: dict[tuple[int, int], str] = {}
    walls = layout.wall_segments()
    per_floor: dict[int, dict[str, int]] = {}
    try:
        with (
            Renderer(config.image_size, config.msaa_samples) as renderer,
            tqdm(total=total_views, disable=not progress, desc="rendering", unit="view") as bar,
        ):
            session = _Session(renderer, walls, config, seed, has_text, partial, bar)
            for floor in floors:
                scene = build_floor(layout, floor)
                renderer.load_scene(scene.mesh, scene.textures)
                runs = {side: _render_run(session, scene, plans[(floor, side)]) for side in run_sides}
                per_floor[floor] = {
                    "database": runs["database"][1],
                    "query_candidates": runs.get("queries", (0, 0))[0],
                    "queries": runs.get("queries", (0, 0))[1],
                }
                if walks:
                    floor_files = _render_walked(session, scene, plans[(floor, "queries")], walked[floor])
                    files.update(floor_files)
                    sides = [f.split("/", 1)[0] for f in floor_files.values()]
                    per_floor[floor]["query_candidates"] = sum(frame.candidate for frame in walked[floor])
                    per_floor[floor]["queries"] = sides.count("queries")
                    per_floor[floor]["stream"] = sides.count("stream")
        keys = [*COUNT_COLUMNS, "stream"] if walks else COUNT_COLUMNS
        totals = {key: sum(c[key] for c in per_floor.values()) for key in keys}
        result = {"per_floor": per_floor, "total": totals}
        if walks:
            _write_walks(partial, walks, files, config.trajectory.stream_length)
        _write_summary(partial, config, seed, layout, result, has_text is not None, walks)
        _finish(partial, out_dir)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    if progress:
        print(counts_table(result))
    return result


def _walked_positions(frames: list[WalkFrame], side: str) -> np.ndarray | None:
    """The (x, y) positions (F, 2) of a floor's walk frames for the query run; None for the database."""
    return np.array([[f.x, f.y] for f in frames]).reshape(-1, 2) if side == "queries" else None


def _write_summary(
    folder: Path,
    config: SynthConfig,
    seed: int,
    layout: Layout,
    counts: dict,
    detector: bool,
    walks: list[list[WalkFrame]],
) -> None:
    """``counts.csv`` (one row per floor) and ``meta.json`` (how the dataset was made)."""
    keys = list(counts["total"])
    with open(folder / "counts.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["floor", *keys])
        for floor, c in counts["per_floor"].items():
            writer.writerow([floor, *(c[k] for k in keys)])
    width, height = config.image_size
    settings = asdict(config)
    if config.trajectory is None:
        del settings["trajectory"]  # a building without walks keeps the meta.json it always had
    defaults = {f.name: f.default for f in fields(SynthConfig)}
    for name in ADDED_FIELDS:  # so do buildings that leave the later fields alone
        if settings[name] == defaults[name]:
            del settings[name]
    meta = {
        "generator": GENERATOR_VERSION,
        "seed": seed,
        "preset": config.name,
        "config": settings,
        "layout": {
            "shape": layout.shape,
            "corridor_width_m": layout.corridor_width_m,
            "walls": len(layout.walls),
            "fixtures": len(layout.fixtures),
            "sign_font": Path(layout.style.sign_font).name,
            "text_font": Path(layout.style.text_font).name,
        },
        "camera": {
            "width": width,
            "height": height,
            "hfov_deg": config.hfov_deg,
            "focal_px": width / 2 / np.tan(np.radians(config.hfov_deg) / 2),
        },
        "conventions": {
            "units": "metres",
            "heading": "degrees counter-clockwise from +x",
            "views_per_keyframe": list(VIEW_OFFSETS_DEG),
            "query_selection": "has_text detector" if detector else f"ground truth word >= {config.query_text_px} px",
            "gts": "ICDAR 2015: x1,y1,...,x4,y4,transcription; ### = do not care",
        },
        "counts": {"per_floor": {str(f): c for f, c in counts["per_floor"].items()}, "total": counts["total"]},
    }
    if not (folder / "queries").is_dir():
        meta["runs"] = ["database"]  # a training set: the query run was not rendered
    if walks:
        meta["walks"] = {
            "walks": len(walks),
            "changing_floors": sum(len({f.floor for f in walk}) > 1 for walk in walks),
            "frames": sum(map(len, walks)),
            "queries": "every query_every-th frame from stream_length on"
            + (", if it shows text (query_selection)" if config.trajectory.query_needs_text else ""),
            "files": "queries/ and stream/ (the other frames); streams.csv: query, frames (oldest first), seconds "
            "before the query; walks.csv: every frame in time order",
        }
    (folder / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
