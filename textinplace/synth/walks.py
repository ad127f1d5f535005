"""The query run as continuous walks: frames along the corridors, some riding a lift or taking the stairs.

:func:`walk_graph` turns a layout's walking lines into a graph (junctions where a line meets another,
plus the lift and stair "portals" in the lobby); :func:`plan_walks` draws walks over it, each a list of
:class:`WalkFrame` with its own pose and time. A transition walk ends at a portal on floor A (facing the
lifts or the stairs) and goes on from the same portal on floor B after the ride. Units: metres, seconds,
degrees counter-clockwise from +x.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from textinplace.synth.building import Layout
from textinplace.synth.camera import Camera
from textinplace.synth.config import SynthConfig, TrajectoryConfig
from textinplace.synth.textures import string_seed

PORTALS = {"lift_bank": "lift", "stair": "stair"}
WOBBLE_MEMORY = 0.8  # AR(1) coefficient of the head's yaw, pitch and roll from frame to frame
HEADING_RADIUS = 1  # the camera looks along the path averaged over this many frames on each side
SIDEWAYS_RADIUS = 2  # the sideways offset turns with the path averaged over this many frames on each side


@dataclass(frozen=True)
class WalkFrame:
    """One frame of a walk: where (x, y, floor), which way (degrees), when (seconds since the walk began)."""

    walk: int
    index: int
    floor: int
    seconds: float
    x: float
    y: float
    heading_deg: float
    height_m: float
    pitch_deg: float
    roll_deg: float
    candidate: bool  # a query candidate (the others only feed streams)

    @property
    def name(self) -> str:
        """The image name without pose: ``f<floor>_walk<walk>_<index>``."""
        return f"f{self.floor}_walk{self.walk:03d}_{self.index:03d}"

    def camera(self, config: SynthConfig) -> Camera:
        width, height = config.image_size
        position = (self.x, self.y, self.height_m)
        return Camera(position, self.heading_deg % 360.0, self.pitch_deg, self.roll_deg, width, height, config.hfov_deg)


@dataclass(frozen=True)
class WalkGraph:
    """Walking lines as a graph: ``points`` (N, 2) metres, ``neighbours`` per node, ``portals`` kind -> node."""

    points: np.ndarray
    neighbours: tuple[tuple[int, ...], ...]
    portals: dict[str, int]


def _foot(point: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, float]:
    """The point of segment start-end nearest ``point``, and its distance."""
    direction = end - start
    t = float(np.clip(np.dot(point - start, direction) / np.dot(direction, direction), 0.0, 1.0))
    foot = start + t * direction
    return foot, float(np.linalg.norm(point - foot))


def walk_graph(layout: Layout, portal_distance_m: float) -> WalkGraph:
    """The graph of ``layout.paths``: a line that ends within a corridor width of another joins it at the
    foot of the perpendicular; each lift bank and stair gets a portal node ``portal_distance_m`` in front
    of it, joined to the nearest node in the lobby."""
    points: list[np.ndarray] = []

    def node(point: np.ndarray) -> int:
        for i, known in enumerate(points):
            if np.linalg.norm(known - point) < 0.05:
                return i
        points.append(np.asarray(point, np.float64))
        return len(points) - 1

    lines = [(np.asarray(a, np.float64), np.asarray(b, np.float64)) for a, b in layout.paths]
    stops: list[set[int]] = [{node(a), node(b)} for a, b in lines]
    edges: set[tuple[int, int]] = set()
    for i, (a, b) in enumerate(lines):
        for end in (a, b):
            for j, (c, d) in enumerate(lines):
                foot, distance = _foot(end, c, d)
                if j != i and distance < layout.corridor_width_m:
                    joint = node(foot)
                    stops[j].add(joint)
                    edges.add((node(end), joint))
    for (a, _), on_line in zip(lines, stops):
        chain = sorted(on_line, key=lambda n: float(np.linalg.norm(points[n] - a)))
        edges.update(zip(chain[:-1], chain[1:]))
    in_lobby = [i for i, p in enumerate(points) if layout.lobby.contains(*p)]
    portals = {}
    for fixture in layout.fixtures:
        if fixture.kind in PORTALS and in_lobby:
            portal = layout.walls[fixture.wall].point(fixture.s, portal_distance_m)
            nearest = min(in_lobby, key=lambda n: float(np.linalg.norm(points[n] - portal)))
            portals[PORTALS[fixture.kind]] = node(portal)
            edges.add((portals[PORTALS[fixture.kind]], nearest))
    neighbours: list[set[int]] = [set() for _ in points]
    for u, v in edges:
        if u != v:
            neighbours[u].add(v)
            neighbours[v].add(u)
    return WalkGraph(np.array(points), tuple(tuple(sorted(n)) for n in neighbours), portals)


def _wander(
    graph: WalkGraph, origin: np.ndarray, towards: int, came_from: int, length: float, rng: np.random.Generator
) -> list[np.ndarray]:
    """Waypoints of a walk of at least ``length`` metres from ``origin`` heading to node ``towards``: at
    each node a random way on (never into a portal), back only at a dead end."""
    waypoints = [origin]
    travelled = 0.0
    previous, target = came_from, towards
    portals = set(graph.portals.values())
    while travelled < length:
        travelled += float(np.linalg.norm(graph.points[target] - waypoints[-1]))
        waypoints.append(graph.points[target])
        options = [n for n in graph.neighbours[target] if n != previous and n not in portals] or [previous]
        previous, target = target, options[int(rng.integers(len(options)))]
    return waypoints


def _random_start(graph: WalkGraph, rng: np.random.Generator) -> tuple[np.ndarray, int, int]:
    """A point on a random edge (drawn by length, portals' edges left out), the node it heads to and the other."""
    portals = set(graph.portals.values())
    edges = [(u, v) for u, near in enumerate(graph.neighbours) for v in near if portals.isdisjoint((u, v))]
    lengths = np.array([np.linalg.norm(graph.points[v] - graph.points[u]) for u, v in edges])
    u, v = edges[int(rng.choice(len(edges), p=lengths / lengths.sum()))]
    return graph.points[u] + rng.uniform() * (graph.points[v] - graph.points[u]), v, u


def _smooth(values: np.ndarray, radius: int) -> np.ndarray:
    """The moving average (N,) of ``values`` (N,) over ``radius`` samples on each side (ends repeated)."""
    padded = np.concatenate([np.repeat(values[:1], radius), values, np.repeat(values[-1:], radius)])
    return np.convolve(padded, np.full(2 * radius + 1, 1 / (2 * radius + 1)), mode="valid")


def _sample(waypoints: list[np.ndarray], count: int, spacing: float, from_end: bool) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points (count, 2) ``spacing`` apart along the polyline (from its start, or ending at its
    end) and the directions (count,) radians of the line there, unwrapped (turns are continuous)."""
    corners = np.array(waypoints)
    steps = np.diff(corners, axis=0)
    keep = np.linalg.norm(steps, axis=1) > 1e-9
    corners = np.concatenate([corners[:1], corners[1:][keep]])
    steps = steps[keep]
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(steps, axis=1))])
    start = cumulative[-1] - (count - 1) * spacing if from_end else 0.0
    s = start + np.arange(count) * spacing
    segment = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(steps) - 1)
    along = (s - cumulative[segment]) / (cumulative[segment + 1] - cumulative[segment])
    points = corners[segment] + steps[segment] * along[:, None]
    return points, np.unwrap(np.arctan2(steps[segment, 1], steps[segment, 0]))


def _wobble(rng: np.random.Generator, count: int, std: float) -> np.ndarray:
    """A slowly varying zero-mean series (count,) of standard deviation ``std`` (AR(1))."""
    series = np.empty(count)
    series[0] = rng.standard_normal() * std
    innovation = std * np.sqrt(1 - WOBBLE_MEMORY**2)
    for k in range(1, count):
        series[k] = WOBBLE_MEMORY * series[k - 1] + innovation * rng.standard_normal()
    return series


def _place(
    layout: Layout, config: SynthConfig, points: np.ndarray, directions: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """The points (count, 2) shifted sideways off the line (one side per walk, drifting; the side turns
    with the line's ``directions`` (count,) radians, smoothed so corners are cut), kept walkable."""
    trajectory = config.trajectory
    side = rng.choice([-1.0, 1.0])
    offsets = side * (rng.uniform(*config.query_offset_m) + _wobble(rng, len(points), trajectory.lateral_drift_m))
    placed = points.copy()
    for k, (point, heading, offset) in enumerate(zip(points, _smooth(directions, SIDEWAYS_RADIUS), offsets)):
        right = np.array([np.sin(heading), -np.cos(heading)])
        for shift in (offset, 0.6 * offset, 0.3 * np.sign(offset), 0.0):
            if layout.walkable(*(point + right * shift), config.wall_clearance_m):
                placed[k] = point + right * shift
                break
    return placed


def _segment(
    graph: WalkGraph,
    layout: Layout,
    config: SynthConfig,
    count: int,
    portal: str | None,
    ends_there: bool,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions (count, 2) and headings (count,) of one floor's part of a walk: from a random point, or
    from ``portal`` (``ends_there``: the part is walked backwards, so it ends at the portal)."""
    spacing = config.trajectory.frame_spacing_m
    length = (count - 1) * spacing + 1e-6
    if portal is None:
        origin, towards, came_from = _random_start(graph, rng)
    else:
        came_from = graph.portals[portal]
        origin, towards = graph.points[came_from], graph.neighbours[came_from][0]
    waypoints = _wander(graph, origin, towards, came_from, length, rng)
    if ends_there:
        waypoints = waypoints[::-1]
    points, directions = _sample(waypoints, count, spacing, from_end=ends_there)
    return _place(layout, config, points, directions, rng), np.degrees(_smooth(directions, HEADING_RADIUS))


@dataclass(frozen=True)
class _WalkPart:
    """``count`` frames of a walk on ``floor``, the first ``start_s`` seconds after the walk began; from or
    (``ends_there``) to ``portal``, or from a random point (None)."""

    floor: int
    count: int
    portal: str | None
    ends_there: bool
    start_s: float


def _parts(
    trajectory: TrajectoryConfig, floors: list[int], start: int, transition: bool, rng: np.random.Generator
) -> list[_WalkPart]:
    """One walk's floors: all of it on ``start``, or a part there, a ride, and the rest on another floor."""
    step_s = trajectory.frame_spacing_m / trajectory.walk_speed_mps
    total = trajectory.frames_per_walk
    if not transition:
        return [_WalkPart(start, total, None, False, 0.0)]
    first = int(rng.integers(trajectory.stream_length + 1, total - trajectory.stream_length))
    portal = "lift" if rng.random() < trajectory.lift_share else "stair"
    if portal == "lift":
        other = [f for f in floors if f != start]
    else:
        other = [f for f in (start - 1, start + 1) if f in floors]
    target = other[int(rng.integers(len(other)))]
    ride_s = (
        trajectory.lift_wait_s + trajectory.lift_s_per_floor * abs(target - start)
        if portal == "lift"
        else trajectory.stair_s_per_floor * abs(target - start)
    )
    return [
        _WalkPart(start, first, portal, True, 0.0),
        _WalkPart(target, total - first, portal, False, (first - 1) * step_s + ride_s),
    ]


def check_trajectory(trajectory: TrajectoryConfig) -> None:
    """Raises ValueError naming the first :class:`TrajectoryConfig` field that cannot make walks."""
    if trajectory.frame_spacing_m <= 0 or trajectory.walk_speed_mps <= 0 or trajectory.coverage <= 0:
        raise ValueError("trajectory: frame_spacing_m, walk_speed_mps and coverage must be positive")
    if trajectory.stream_length < 0 or trajectory.query_every < 1:
        raise ValueError("trajectory: stream_length must be >= 0 and query_every >= 1")
    if trajectory.frames_per_walk < 2 * trajectory.stream_length + 3:
        raise ValueError(
            f"trajectory: frames_per_walk={trajectory.frames_per_walk} must be at least 2 * stream_length + 3 "
            f"= {2 * trajectory.stream_length + 3} (a query with its stream on each side of a ride)"
        )
    if not 0.0 <= trajectory.transition_share <= 1.0 or not 0.0 <= trajectory.lift_share <= 1.0:
        raise ValueError("trajectory: transition_share and lift_share are shares in [0, 1]")


def plan_walks(layout: Layout, config: SynthConfig, seed: int) -> list[list[WalkFrame]]:
    """The walks of the query run (same seed, same walks), each its frames in time order.

    Each floor starts ``round(coverage * path length / spacing / frames_per_walk)`` walks (at least one);
    ``round(transition_share * walks)`` of them (drawn) change floors, when the building has two.

    Raises:
        ValueError: ``config.trajectory`` is None or holds a value that cannot make walks.
    """
    trajectory = config.trajectory
    if trajectory is None:
        raise ValueError("plan_walks needs config.trajectory (a TrajectoryConfig)")
    check_trajectory(trajectory)
    rng = np.random.default_rng(string_seed("walks", seed))
    graph = walk_graph(layout, trajectory.portal_distance_m)
    floors = list(range(config.first_floor, config.first_floor + config.floors))
    path_m = sum(float(np.linalg.norm(np.subtract(b, a))) for a, b in layout.paths)
    per_floor = max(1, round(trajectory.coverage * path_m / trajectory.frame_spacing_m / trajectory.frames_per_walk))
    count = per_floor * len(floors)
    can_change = len(floors) > 1 and {"lift", "stair"} <= set(graph.portals)
    transitions = round(trajectory.transition_share * count) if can_change else 0
    riding = set(rng.permutation(count)[:transitions].tolist())
    step_s = trajectory.frame_spacing_m / trajectory.walk_speed_mps
    walks = []
    for w in range(count):
        phase = int(rng.integers(trajectory.query_every))
        frames: list[WalkFrame] = []
        for part in _parts(trajectory, floors, floors[w % len(floors)], w in riding, rng):
            points, headings = _segment(graph, layout, config, part.count, part.portal, part.ends_there, rng)
            yaw = _wobble(rng, part.count, trajectory.yaw_wobble_deg)
            pitch = _wobble(rng, part.count, config.query_tilt_jitter_deg / 2)
            roll = _wobble(rng, part.count, config.query_tilt_jitter_deg / 2)
            height = config.camera_height_m + rng.uniform(-1, 1) * config.query_height_jitter_m
            for k in range(part.count):
                index = len(frames)
                frames.append(
                    WalkFrame(
                        walk=w,
                        index=index,
                        floor=part.floor,
                        seconds=round(part.start_s + k * step_s, 3),
                        x=float(points[k, 0]),
                        y=float(points[k, 1]),
                        heading_deg=float(headings[k] + yaw[k]),
                        height_m=float(height),
                        pitch_deg=float(pitch[k]),
                        roll_deg=float(roll[k]),
                        candidate=index >= trajectory.stream_length + phase
                        and (index - trajectory.stream_length - phase) % trajectory.query_every == 0,
                    )
                )
        walks.append(frames)
    return walks
