"""A procedural multi-floor building whose floors look alike and differ in their text.

:func:`make_layout` draws, from a seed, the plan every floor shares: corridors in an I, L or T, a lift
lobby, walls, doors, lights, the places of posters, fire hydrants and signs, wall colours and fonts.
:func:`build_floor` dresses one floor: the same geometry and the same shared posters, with that floor's
room numbers (401, 402 ... on floor 4), floor signs ("4F", "4") and a few notices of its own.
Units are metres; x, y horizontal, z up; the floor's slab is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from textinplace.synth.config import SynthConfig
from textinplace.synth.geometry import Mesh, MeshBuilder
from textinplace.synth.render import Texture
from textinplace.synth.textures import (
    BOLD_FONTS,
    REGULAR_FONTS,
    RGB,
    Plate,
    TextLine,
    available_fonts,
    ceiling_texture,
    floor_texture,
    poster,
    string_seed,
    text_plate,
    wall_texture,
    wood_texture,
)

MOUNT_OFFSET_M = 0.012
DOOR_WIDTH_M = 0.9
DOOR_HEIGHT_M = 2.1
PLATE_HEIGHT_M = 1.55
FLOOR_TILE_M = 1.2

ROOM_LABELS = ("Office", "Lab", "Meeting Room", "Classroom", "Storage", "Studio", "Archive")
SHARED_POSTERS = (
    ("Welcome", ("Maze Building",)),
    ("Recycle", ("Paper Plastic Glass",)),
    ("Quiet Please", ("Study Area",)),
    ("Wash Your Hands", ("Stay Healthy",)),
    ("No Smoking", ("Thank You",)),
    ("Library", ("Open 9 to 21",)),
    ("Art Week", ("Gallery Hall",)),
    ("Save Energy", ("Lights Off",)),
)
EVENTS = (
    "Robotics Club",
    "Career Fair",
    "Chess Night",
    "Blood Drive",
    "Open Day",
    "Yoga Class",
    "Film Night",
    "Math Contest",
    "Book Swap",
    "Jazz Concert",
    "Coding Camp",
    "Photo Walk",
    "Seminar",
    "Tea Party",
)
DAYS = ("Monday", "Tuesday", "Wednesday", "Thursday", "Friday")
HOTLINE = "12345"

WALL_COLOURS = ((0.93, 0.91, 0.86), (0.86, 0.89, 0.92), (0.92, 0.87, 0.80), (0.83, 0.88, 0.82), (0.94, 0.94, 0.94))
DADO_COLOURS = ((0.55, 0.60, 0.68), (0.62, 0.52, 0.45), (0.50, 0.58, 0.52), (0.70, 0.68, 0.62))
FLOOR_TILES = (
    ((205, 198, 182), (160, 150, 138)),
    ((190, 190, 195), (120, 125, 135)),
    ((200, 180, 150), (180, 160, 130)),
)
PLATE_STYLES = (
    ((28, 52, 96), (255, 255, 255)),
    ((25, 25, 25), (245, 245, 245)),
    ((235, 235, 230), (20, 20, 20)),
    ((110, 30, 35), (255, 255, 255)),
)
DOOR_PAINTS = (None, (0.45, 0.55, 0.70), (0.75, 0.72, 0.65), (0.55, 0.35, 0.30))


@dataclass(frozen=True)
class Rect:
    """An axis-aligned walkable rectangle, metres."""

    x0: float
    y0: float
    x1: float
    y1: float

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        return self.x0 + margin <= x <= self.x1 - margin and self.y0 + margin <= y <= self.y1 - margin

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)


@dataclass(frozen=True)
class Wall:
    """A full-height wall face: ``start`` to ``end`` runs to the right of one facing it; ``normal`` points inside."""

    start: tuple[float, float]
    end: tuple[float, float]
    normal: tuple[float, float]
    zone: str  # "corridor", "lobby", "end" (a corridor's end) or "jamb" (too short to dress)

    @property
    def length(self) -> float:
        return float(np.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1]))

    @property
    def tangent(self) -> np.ndarray:
        return (np.subtract(self.end, self.start)) / self.length

    def point(self, s: float, offset: float = 0.0) -> np.ndarray:
        """The point (2,) ``s`` metres along the wall and ``offset`` metres in front of it."""
        return np.asarray(self.start) + self.tangent * s + np.asarray(self.normal) * offset


@dataclass(frozen=True)
class Fixture:
    """Something every floor has at the same place: a ``kind`` centred ``s`` metres along wall ``wall``.

    ``variant`` picks the room label, the poster, the restroom or the notice slot, depending on the kind.
    """

    kind: str
    wall: int
    s: float
    variant: int = 0


@dataclass(frozen=True)
class Style:
    """Colours and fonts of a building (shared by its floors)."""

    wall_colour: tuple[float, float, float]
    dado_colour: tuple[float, float, float]
    dado_height_m: float
    floor_tiles: tuple[RGB, RGB]
    door_paint: tuple[float, float, float] | None
    plate_background: RGB
    plate_text: RGB
    sign_font: str
    text_font: str


@dataclass(frozen=True)
class Layout:
    """The plan shared by all floors of a building.

    ``paths`` are the walking lines (start, end) the runs follow, ``lights`` the ceiling lights (L, 3),
    ``hanging_exits`` the EXIT signs hung across corridors as (x, y, axis) with axis "x" or "y".
    """

    seed: int
    shape: str
    corridor_width_m: float
    ceiling_m: float
    rects: tuple[Rect, ...]
    lobby: Rect
    walls: tuple[Wall, ...]
    fixtures: tuple[Fixture, ...]
    paths: tuple[tuple[tuple[float, float], tuple[float, float]], ...]
    lights: np.ndarray
    hanging_exits: tuple[tuple[float, float, str], ...]
    style: Style

    def walkable(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether (x, y) lies inside the corridors or the lobby, at least ``margin`` metres from every wall."""
        if not any(r.contains(x, y) for r in self.rects):
            return False
        segments = self.wall_segments()
        start, direction = segments[:, 0], segments[:, 1] - segments[:, 0]
        t = np.clip(
            np.einsum("ij,ij->i", [x, y] - start, direction) / np.einsum("ij,ij->i", direction, direction), 0, 1
        )
        return bool(np.min(np.linalg.norm(start + direction * t[:, None] - [x, y], axis=1)) >= margin)

    def wall_segments(self) -> np.ndarray:
        """All walls as 2D segments, (W, 2, 2) float64: [wall, start/end, x/y]."""
        return np.array([[w.start, w.end] for w in self.walls], np.float64)


@dataclass(frozen=True)
class TextWord:
    """A word in the scene: ``corners`` (4, 3) top-left, top-right, bottom-right, bottom-left; ``source`` its sign."""

    text: str
    corners: np.ndarray
    source: str


@dataclass(frozen=True)
class FloorScene:
    """One dressed floor: static ``mesh`` with its ``textures``, and every ``words`` it shows."""

    floor: int
    mesh: Mesh
    textures: dict[str, Texture]
    words: tuple[TextWord, ...]


def _dm(value: float) -> int:
    """Metres to whole decimetres (the plan's grid)."""
    return int(round(value * 10))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges of the True runs of a 1D boolean array."""
    padded = np.concatenate([[0], mask.astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(padded))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist()))


def extract_walls(
    rects_dm: list[tuple[int, int, int, int]],
) -> list[tuple[tuple[float, float], tuple[float, float], tuple[float, float]]]:
    """The boundary of the union of rectangles (decimetres) as wall faces (start, end, inward normal) in metres."""
    x_min = min(r[0] for r in rects_dm)
    y_min = min(r[1] for r in rects_dm)
    nx = max(r[2] for r in rects_dm) - x_min
    ny = max(r[3] for r in rects_dm) - y_min
    occupied = np.zeros((nx + 2, ny + 2), bool)
    for x0, y0, x1, y1 in rects_dm:
        occupied[x0 - x_min + 1 : x1 - x_min + 1, y0 - y_min + 1 : y1 - y_min + 1] = True
    walls = []
    change = occupied[1:, :] != occupied[:-1, :]  # edge e lies at x = x_min + e
    for e in range(change.shape[0]):
        x = (x_min + e) / 10
        for inside_positive in (True, False):
            mask = change[e] & (occupied[e + 1] if inside_positive else occupied[e])
            for j0, j1 in _runs(mask):
                lo, hi = (y_min + j0 - 1) / 10, (y_min + j1 - 1) / 10
                if inside_positive:
                    walls.append(((x, lo), (x, hi), (1.0, 0.0)))
                else:
                    walls.append(((x, hi), (x, lo), (-1.0, 0.0)))
    change = occupied[:, 1:] != occupied[:, :-1]  # edge e lies at y = y_min + e
    for e in range(change.shape[1]):
        y = (y_min + e) / 10
        for inside_positive in (True, False):
            mask = change[:, e] & (occupied[:, e + 1] if inside_positive else occupied[:, e])
            for i0, i1 in _runs(mask):
                lo, hi = (x_min + i0 - 1) / 10, (x_min + i1 - 1) / 10
                if inside_positive:
                    walls.append(((hi, y), (lo, y), (0.0, 1.0)))
                else:
                    walls.append(((lo, y), (hi, y), (0.0, -1.0)))
    return walls


def _fill_corridor_wall(wall_index: int, wall: Wall, spacing: float, rng: np.random.Generator) -> list[Fixture]:
    """Doors at about ``spacing`` along a corridor wall, a decoration in each gap wide enough."""
    margin = 0.5
    doors = []
    s = margin + 0.6 + rng.uniform(0.0, spacing / 2)
    while s + 1.0 <= wall.length - margin:
        doors.append(s)
        s += spacing * rng.uniform(0.85, 1.15)
    fixtures = [Fixture("room", wall_index, d, int(rng.integers(len(ROOM_LABELS)))) for d in doors]
    edges = [margin] + [e for d in doors for e in (d - 0.6, d + 1.0)] + [wall.length - margin]
    for a, b in zip(edges[0::2], edges[1::2]):
        if b - a < 1.1:
            continue
        kind = str(rng.choice(["poster", "poster", "hydrant", "none"], p=[0.35, 0.25, 0.2, 0.2]))
        if kind != "none":
            fixtures.append(Fixture(kind, wall_index, (a + b) / 2, int(rng.integers(len(SHARED_POSTERS)))))
    return fixtures


def make_layout(config: SynthConfig, seed: int) -> Layout:
    """The plan of the building drawn from ``seed`` (same seed, same plan)."""
    rng = np.random.default_rng(string_seed("layout", seed))
    shape = str(config.shapes[int(rng.integers(len(config.shapes)))])
    half = int(round(rng.uniform(*config.corridor_width_m) * 5))  # half width, decimetres
    width_dm = 2 * half
    length = _dm(rng.uniform(*config.main_corridor_m))
    branch = _dm(rng.uniform(*config.branch_corridor_m))
    if shape == "I":  # one long corridor as long as the others' two
        length += branch
    lobby_half = int(round(rng.uniform(*config.lobby_width_m) * 5))
    lobby_depth = _dm(rng.uniform(*config.lobby_depth_m))
    lobby_x = int(
        rng.integers(
            max(lobby_half + 15, round(0.35 * length)), min(length - lobby_half - 15, round(0.65 * length)) + 1
        )
    )
    opening_half = lobby_half - 12
    main = (0, -half, length, half)
    opening = (lobby_x - opening_half, -half - 2, lobby_x + opening_half, -half)
    lobby = (lobby_x - lobby_half, -half - 2 - lobby_depth, lobby_x + lobby_half, -half - 2)
    rects_dm = [main, opening, lobby]
    paths = []
    exits: list[tuple[float, float, str]] = [(2.5, 0.0, "x"), (lobby_x / 10, 0.0, "x")]
    if shape == "I":
        paths.append(((0.9, 0.0), (length / 10 - 0.9, 0.0)))
    else:
        if shape == "L":
            branch_x = length - half
        else:
            branch_x = int(rng.integers(round(0.3 * length), round(0.7 * length) + 1))
        rects_dm.append((branch_x - half, half, branch_x + half, half + branch))
        main_end = length / 10 - (half / 10 if shape == "L" else 0.9)
        paths.append(((0.9, 0.0), (main_end, 0.0)))
        paths.append(((branch_x / 10, half / 10), (branch_x / 10, (half + branch) / 10 - 0.9)))
        exits.append((branch_x / 10, (half + branch) / 10 - 2.0, "y"))
    lobby_rect = Rect(*(v / 10 for v in lobby))
    paths.append(((lobby_x / 10, -half / 10), lobby_rect.centre))
    rects = tuple(Rect(*(v / 10 for v in r)) for r in rects_dm)
    width = width_dm / 10

    walls: list[Wall] = []
    for start, end, normal in extract_walls(rects_dm):
        mid = (np.add(start, end) / 2) + np.multiply(normal, 0.05)
        length_m = float(np.hypot(end[0] - start[0], end[1] - start[1]))
        if length_m < 0.5:
            zone = "jamb"
        elif lobby_rect.contains(*mid):
            zone = "lobby"
        elif length_m <= width + 0.05:
            zone = "end"
        else:
            zone = "corridor"
        walls.append(Wall(start, end, normal, zone))

    spacing = rng.uniform(*config.door_spacing_m)
    fixtures: list[Fixture] = []
    for index, wall in enumerate(walls):
        if wall.zone == "corridor":
            fixtures += _fill_corridor_wall(index, wall, spacing, rng)
        elif wall.zone == "end":
            is_exit = wall.normal == (1.0, 0.0) and wall.start[0] == 0.0
            fixtures.append(
                Fixture(
                    "exit_door" if is_exit else "poster", index, wall.length / 2, int(rng.integers(len(SHARED_POSTERS)))
                )
            )
        elif wall.zone == "lobby":
            if wall.normal == (0.0, 1.0):
                fixtures.append(Fixture("lift_bank", index, wall.length / 2))
            elif wall.normal == (1.0, 0.0):
                fixtures.append(Fixture("stair", index, wall.length / 2))
            elif wall.normal == (-1.0, 0.0):
                fixtures.append(Fixture("notice", index, wall.length / 2 - 1.0, 0))
                fixtures.append(Fixture("poster", index, wall.length / 2 + 0.8, int(rng.integers(len(SHARED_POSTERS)))))
    fixtures = _assign_special_doors(fixtures, walls, (lobby_x / 10, -half / 10), config.unique_notices, rng)

    lights = []
    for start, end in paths:
        direction = np.subtract(end, start)
        span = float(np.linalg.norm(direction))
        for s in np.arange(config.light_spacing_m / 2, span, config.light_spacing_m):
            lights.append([*(np.asarray(start) + direction * s / span), config.ceiling_height_m - 0.25])
    lights = [p for p in lights if not lobby_rect.contains(p[0], p[1])]
    cx, cy = lobby_rect.centre
    qx, qy = (lobby_rect.x1 - lobby_rect.x0) / 4, (lobby_rect.y1 - lobby_rect.y0) / 4
    lights += [[cx + dx, cy + dy, config.ceiling_height_m - 0.25] for dx in (-qx, qx) for dy in (-qy, qy)]

    fonts_bold, fonts_regular = available_fonts(BOLD_FONTS), available_fonts(REGULAR_FONTS)
    plate_background, plate_text = PLATE_STYLES[int(rng.integers(len(PLATE_STYLES)))]
    style = Style(
        wall_colour=WALL_COLOURS[int(rng.integers(len(WALL_COLOURS)))],
        dado_colour=DADO_COLOURS[int(rng.integers(len(DADO_COLOURS)))],
        dado_height_m=float(rng.choice([0.0, 1.0, 1.2])),
        floor_tiles=FLOOR_TILES[int(rng.integers(len(FLOOR_TILES)))],
        door_paint=DOOR_PAINTS[int(rng.integers(len(DOOR_PAINTS)))],
        plate_background=plate_background,
        plate_text=plate_text,
        sign_font=fonts_bold[int(rng.integers(len(fonts_bold)))],
        text_font=fonts_regular[int(rng.integers(len(fonts_regular)))],
    )
    return Layout(
        seed=seed,
        shape=shape,
        corridor_width_m=width,
        ceiling_m=config.ceiling_height_m,
        rects=rects,
        lobby=lobby_rect,
        walls=tuple(walls),
        fixtures=tuple(fixtures),
        paths=tuple((tuple(map(float, a)), tuple(map(float, b))) for a, b in paths),
        lights=np.asarray(lights, np.float32),
        hanging_exits=tuple(exits),
        style=style,
    )


def _assign_special_doors(
    fixtures: list[Fixture],
    walls: list[Wall],
    lobby_entrance: tuple[float, float],
    unique_notices: int,
    rng: np.random.Generator,
) -> list[Fixture]:
    """Turn the two doors nearest the lobby into restrooms, one more into a staff door, and some
    decorations into floor-specific notices; make sure there is a fire hydrant."""

    def distance(f: Fixture) -> float:
        return float(np.linalg.norm(walls[f.wall].point(f.s) - lobby_entrance))

    rooms = sorted((i for i, f in enumerate(fixtures) if f.kind == "room"), key=lambda i: distance(fixtures[i]))
    result = list(fixtures)
    for variant, i in enumerate(rooms[:2]):
        result[i] = Fixture("restroom", fixtures[i].wall, fixtures[i].s, variant)
    if len(rooms) > 4:
        i = rooms[2 + int(rng.integers(len(rooms) - 2))]
        result[i] = Fixture("staff", fixtures[i].wall, fixtures[i].s)
    decorations = [
        i for i, f in enumerate(result) if f.kind in ("poster", "hydrant") and walls[f.wall].zone == "corridor"
    ]
    if decorations and not any(result[i].kind == "hydrant" for i in decorations):
        result[decorations[0]] = Fixture("hydrant", result[decorations[0]].wall, result[decorations[0]].s)
    posters = [i for i in decorations if result[i].kind == "poster"]
    chosen = rng.permutation(len(posters))[:unique_notices] if posters else []
    for slot, k in enumerate(sorted(int(c) for c in chosen)):
        i = posters[k]
        result[i] = Fixture("notice", result[i].wall, result[i].s, slot + 1)
    return result


class _FloorDresser:
    """Builds the mesh, textures and words of one floor from the layout."""

    def __init__(self, layout: Layout, floor: int) -> None:
        self.layout = layout
        self.floor = floor
        self.style = layout.style
        self.rng = np.random.default_rng(string_seed("floor", layout.seed, floor))
        self.mesh = MeshBuilder()
        self.textures: dict[str, Texture] = {
            "white": Texture(np.full((1, 1, 3), 255, np.uint8)),
            "wall": Texture(wall_texture(), repeat=True),
            "floor": Texture(floor_texture(self.style.floor_tiles), repeat=True),
            "ceiling": Texture(ceiling_texture(), repeat=True),
            "wood": Texture(wood_texture()),
        }
        self.words: list[TextWord] = []
        fixtures = layout.fixtures
        rooms = sorted(
            (i for i, f in enumerate(fixtures) if f.kind == "room"), key=lambda i: self._path_order(fixtures[i])
        )
        digits = 2 if len(rooms) <= 99 else 3
        self.room_numbers = {i: f"{floor}{rank + 1:0{digits}d}" for rank, i in enumerate(rooms)}

    # -- placing things on walls ------------------------------------------------------------------
    def wall_quad(self, wall: Wall, s: float, z: float, size: tuple[float, float], offset: float) -> np.ndarray:
        """Corners (4, 3) of a ``size`` (width, height) rectangle centred ``s`` along ``wall`` at height ``z``."""
        centre = wall.point(s, offset)
        half_w = wall.tangent * size[0] / 2
        top, bottom = z + size[1] / 2, z - size[1] / 2
        return np.array(
            [
                [*(centre - half_w), top],
                [*(centre + half_w), top],
                [*(centre + half_w), bottom],
                [*(centre - half_w), bottom],
            ]
        )

    def place(self, plate: Plate, key: str, corners: np.ndarray, source: str) -> None:
        """Draw ``plate`` on the quad ``corners`` and record its words in 3D."""
        self.textures.setdefault(key, Texture(plate.pixels))
        self.mesh.quad(corners, key)
        tl, tr, _, bl = corners
        for word in plate.words:
            u0, v0, u1, v1 = word.box
            quad = [tl + (tr - tl) * u + (bl - tl) * v for u, v in ((u0, v0), (u1, v0), (u1, v1), (u0, v1))]
            self.words.append(TextWord(word.text, np.asarray(quad), source))

    def mount(
        self, plate: Plate, key: str, wall: Wall, s: float, z: float, source: str, offset: float = MOUNT_OFFSET_M
    ) -> None:
        self.place(plate, key, self.wall_quad(wall, s, z, plate.size_m, offset), source)

    def box_on_wall(
        self, wall: Wall, s: float, z: float, size: tuple[float, float, float], colour: tuple[float, float, float]
    ) -> None:
        """A box ``size`` (along, height, depth) standing out of the wall."""
        centre = wall.point(s, size[2] / 2)
        yaw = float(np.degrees(np.arctan2(wall.tangent[1], wall.tangent[0])))
        self.mesh.box((centre[0], centre[1], z), (size[0], size[2], size[1]), colour, yaw_deg=yaw)

    # -- text ---------------------------------------------------------------------------------------
    def plate(
        self,
        lines: list[tuple[str, float]],
        px_per_m: float,
        padding_m: float,
        *,
        bold: bool = True,
        colours: tuple[RGB, RGB] | None = None,
        size_m: tuple[float, float] | None = None,
    ) -> tuple[Plate, str]:
        background, ink = colours or (self.style.plate_background, self.style.plate_text)
        font = self.style.sign_font if bold else self.style.text_font
        plate = text_plate(
            [TextLine(t, g, font, ink) for t, g in lines], background, px_per_m, padding_m, size_m=size_m
        )
        key = f"plate:{lines}:{background}:{ink}:{size_m}:{bold}"
        return plate, key

    def exit_sign(self) -> tuple[Plate, str]:
        return self.plate([("EXIT", 0.10)], 400, 0.035, colours=((20, 140, 60), (255, 255, 255)))

    # -- fixtures -----------------------------------------------------------------------------------
    def door(
        self,
        wall: Wall,
        s: float,
        width: float,
        colour: tuple[float, float, float] | None,
        frame: tuple[float, float, float] = (0.35, 0.35, 0.38),
    ) -> None:
        """A door leaf (wood texture when ``colour`` is None), its frame and a handle."""
        corners = self.wall_quad(wall, s, DOOR_HEIGHT_M / 2, (width, DOOR_HEIGHT_M), 0.006)
        if colour is None:
            self.mesh.quad(corners, "wood")
        else:
            self.mesh.quad(corners, "white", colour)
        jamb = 0.07
        for side in (-1, 1):
            self.box_on_wall(
                wall,
                s + side * (width + jamb) / 2,
                (DOOR_HEIGHT_M + jamb) / 2,
                (jamb, DOOR_HEIGHT_M + jamb, 0.05),
                frame,
            )
        self.box_on_wall(wall, s, DOOR_HEIGHT_M + jamb / 2, (width, jamb, 0.05), frame)
        self.box_on_wall(wall, s + width / 2 - 0.1, 1.0, (0.12, 0.03, 0.07), (0.75, 0.75, 0.72))

    def fixture(self, fixture: Fixture, room_number: str) -> None:
        wall = self.layout.walls[fixture.wall]
        s = fixture.s
        kind = fixture.kind
        if kind in ("room", "restroom", "staff"):
            self.door(wall, s, DOOR_WIDTH_M, self.style.door_paint)
            if kind == "room":
                lines = [(room_number, 0.12), (ROOM_LABELS[fixture.variant], 0.03)]
                source = "door"
            elif kind == "restroom":
                lines = [(("Men", "Women")[fixture.variant], 0.07), ("Restroom", 0.03)]
                source = "restroom"
            else:
                lines = [("Staff Only", 0.05)]
                source = "staff"
            plate, key = self.plate(lines, 500, 0.04)
            self.mount(plate, key, wall, s + DOOR_WIDTH_M / 2 + 0.12 + plate.size_m[0] / 2, PLATE_HEIGHT_M, source)
        elif kind == "exit_door":
            self.door(wall, s, 1.0, (0.3, 0.55, 0.35))
            plate, key = self.exit_sign()
            self.mount(plate, key, wall, s, DOOR_HEIGHT_M + 0.25, "exit")
        elif kind == "lift_bank":
            self.lift_bank(wall, s)
        elif kind == "stair":
            self.door(wall, s, 1.0, (0.6, 0.25, 0.2))
            plate, key = self.exit_sign()
            self.mount(plate, key, wall, s, DOOR_HEIGHT_M + 0.25, "exit")
            plate, key = self.plate([(str(self.floor), 0.30)], 250, 0.06)
            self.mount(plate, key, wall, s - 0.5 - 0.15 - plate.size_m[0] / 2, 1.6, "floor_sign")
            plate, key = self.plate([("Stair A", 0.05)], 500, 0.03)
            self.mount(plate, key, wall, s + 0.5 + 0.15 + plate.size_m[0] / 2, PLATE_HEIGHT_M, "stair")
        elif kind == "poster":
            self.poster(wall, s, self.floor_poster(fixture.variant))
        elif kind == "hydrant":
            self.hydrant(wall, s)
        elif kind == "notice":
            self.notice(wall, s, fixture.variant)

    def floor_poster(self, variant: int) -> int:
        """The shared poster at a slot, now and then swapped on this floor."""
        if self.rng.random() < 0.12:
            return int(self.rng.integers(len(SHARED_POSTERS)))
        return variant

    def poster(self, wall: Wall, s: float, variant: int) -> None:
        title, body = SHARED_POSTERS[variant]
        accent = tuple(int(c) for c in np.random.default_rng(string_seed("accent", title)).integers(30, 200, 3))
        plate = poster(
            TextLine(title, 0.05, self.style.sign_font, (255, 255, 255)),
            [TextLine(b, 0.025, self.style.text_font, (30, 30, 30)) for b in body],
            (0.6, 0.85),
            (245, 242, 235),
            accent,
            600,
        )
        self.box_on_wall(wall, s, 1.5, (0.64, 0.89, 0.015), (0.2, 0.2, 0.2))
        self.mount(plate, f"poster:{variant}", wall, s, 1.5, "poster", offset=0.015 + MOUNT_OFFSET_M)

    def notice(self, wall: Wall, s: float, slot: int) -> None:
        """A cork board with two notices of this floor (events with room numbers and days)."""
        self.box_on_wall(wall, s, 1.45, (1.0, 0.75, 0.02), (0.55, 0.4, 0.25))
        numbers = sorted(self.room_numbers.values()) or [f"{self.floor}01"]
        for k, dx in enumerate((-0.25, 0.25)):
            rng = np.random.default_rng(string_seed("notice", self.layout.seed, self.floor, slot, k))
            lines = [
                (str(rng.choice(EVENTS)), 0.03),
                (f"Room {numbers[int(rng.integers(len(numbers)))]}", 0.022),
                (f"{rng.choice(DAYS)} {int(rng.integers(9, 19))}:00", 0.018),
            ]
            plate, key = self.plate(
                lines, 800, 0.02, bold=False, colours=((250, 250, 245), (20, 20, 30)), size_m=(0.4, 0.55)
            )
            self.mount(plate, key, wall, s + dx, 1.45, "notice", offset=0.02 + MOUNT_OFFSET_M)

    def hydrant(self, wall: Wall, s: float) -> None:
        """A red cabinet with "Fire Hydrant" and the hotline, an extinguisher beside it."""
        depth = 0.16
        s_cabinet, s_extinguisher = s - 0.15, s + 0.45
        self.box_on_wall(wall, s_cabinet, 1.0, (0.7, 0.9, depth), (0.75, 0.1, 0.1))
        plate, key = self.plate(
            [("Fire Hydrant", 0.06), (f"Emergency {HOTLINE}", 0.035)],
            400,
            0.03,
            colours=((200, 25, 25), (255, 255, 255)),
            size_m=(0.62, 0.36),
        )
        self.mount(plate, key, wall, s_cabinet, 1.2, "hydrant", offset=depth + MOUNT_OFFSET_M)
        foot = wall.point(s_extinguisher, 0.14)
        self.mesh.cylinder((foot[0], foot[1]), (0.05, 0.6), 0.08, (0.8, 0.08, 0.08))
        self.mesh.cylinder((foot[0], foot[1]), (0.6, 0.68), 0.03, (0.1, 0.1, 0.1))
        self.box_on_wall(wall, s_extinguisher, 0.03, (0.3, 0.06, 0.3), (0.2, 0.2, 0.2))
        plate, key = self.plate([("FIRE EXTINGUISHER", 0.025)], 600, 0.015, colours=((200, 25, 25), (255, 255, 255)))
        self.mount(plate, key, wall, s_extinguisher, 0.95, "hydrant")

    def lift_bank(self, wall: Wall, s: float) -> None:
        """Two lifts with floor indicators, and the big floor sign ("4F") between them."""
        sign, key = self.plate([(f"{self.floor}F", 0.50)], 200, 0.1)
        self.mount(sign, key, wall, s, 1.75, "floor_sign")
        for side in (-1, 1):
            centre = s + side * (sign.size_m[0] / 2 + 0.4 + 0.6)
            corners = self.wall_quad(wall, centre, 1.1, (1.1, 2.2), 0.006)
            self.mesh.quad(corners, "white", (0.72, 0.73, 0.75))
            self.box_on_wall(wall, centre, 1.1, (0.01, 2.2, 0.012), (0.3, 0.3, 0.32))
            for edge in (-1, 1):
                self.box_on_wall(wall, centre + edge * 0.6, 1.15, (0.1, 2.3, 0.06), (0.55, 0.56, 0.58))
            self.box_on_wall(wall, centre, 2.33, (1.3, 0.1, 0.06), (0.55, 0.56, 0.58))
            indicator, key = self.plate([(str(self.floor), 0.10)], 400, 0.03, colours=((15, 15, 15), (255, 60, 40)))
            self.mount(indicator, key, wall, centre, 2.6, "lift")
            self.box_on_wall(wall, centre + side * 0.8, 1.1, (0.1, 0.18, 0.02), (0.7, 0.7, 0.7))

    def hanging_exit(self, x: float, y: float, axis: str) -> None:
        """A double-sided EXIT sign hung across the corridor (faces look along ``axis``)."""
        plate, key = self.exit_sign()
        w, h = plate.size_m
        z = self.layout.ceiling_m - 0.45
        along = np.array([0.0, 1.0]) if axis == "x" else np.array([1.0, 0.0])
        normal = np.array([along[1], -along[0]])
        for side in (1, -1):
            n = normal * side
            right = np.array([-n[1], n[0]])
            centre = np.array([x, y]) + n * 0.02
            corners = np.array(
                [
                    [*(centre - right * w / 2), z + h / 2],
                    [*(centre + right * w / 2), z + h / 2],
                    [*(centre + right * w / 2), z - h / 2],
                    [*(centre - right * w / 2), z - h / 2],
                ]
            )
            self.place(plate, key, corners, "exit")
        body = (0.02, w + 0.02, h + 0.02) if axis == "x" else (w + 0.02, 0.02, h + 0.02)
        self.mesh.box((x, y, z), body, (0.9, 0.9, 0.9))
        self.mesh.box(
            (x, y, (z + h / 2 + self.layout.ceiling_m) / 2),
            (0.02, 0.02, self.layout.ceiling_m - z - h / 2),
            (0.5, 0.5, 0.5),
        )

    # -- surfaces -----------------------------------------------------------------------------------
    def surfaces(self) -> None:
        """Floor and ceiling over the bounding box, walls with dado and skirting."""
        x0 = min(r.x0 for r in self.layout.rects)
        y0 = min(r.y0 for r in self.layout.rects)
        x1 = max(r.x1 for r in self.layout.rects)
        y1 = max(r.y1 for r in self.layout.rects)
        top = self.layout.ceiling_m
        uv = np.array([[x0, y1], [x1, y1], [x1, y0], [x0, y0]]) / FLOOR_TILE_M
        self.mesh.quad([[x0, y1, 0], [x1, y1, 0], [x1, y0, 0], [x0, y0, 0]], "floor", uv=uv)
        self.mesh.quad([[x0, y0, top], [x1, y0, top], [x1, y1, top], [x0, y1, top]], "ceiling", uv=uv[[3, 2, 1, 0]])
        dado = self.style.dado_height_m
        for wall in self.layout.walls:
            a = float(np.dot(wall.start, wall.tangent))
            b = a + wall.length
            bands = [(dado, top, self.style.wall_colour)] + ([(0.0, dado, self.style.dado_colour)] if dado else [])
            for z0, z1, colour in bands:
                corners = [[*wall.start, z1], [*wall.end, z1], [*wall.end, z0], [*wall.start, z0]]
                self.mesh.quad(corners, "wall", colour, uv=np.array([[a, -z1], [b, -z1], [b, -z0], [a, -z0]]))
            skirting = self.wall_quad(wall, wall.length / 2, 0.05, (wall.length, 0.1), 0.004)
            self.mesh.quad(skirting, "white", (0.25, 0.22, 0.2))

    def build(self) -> FloorScene:
        self.surfaces()
        for i, fixture in enumerate(self.layout.fixtures):
            self.fixture(fixture, self.room_numbers.get(i, ""))
        for x, y, axis in self.layout.hanging_exits:
            self.hanging_exit(x, y, axis)
        return FloorScene(self.floor, self.mesh.build(), self.textures, tuple(self.words))

    def _path_order(self, fixture: Fixture) -> tuple[int, float]:
        """Rooms are numbered along the walking paths: by path, then by distance along it."""
        point = self.layout.walls[fixture.wall].point(fixture.s)
        best = (0, 0.0, np.inf)
        for index, (start, end) in enumerate(self.layout.paths):
            direction = np.subtract(end, start)
            span = float(np.linalg.norm(direction))
            t = float(np.clip(np.dot(point - start, direction) / span, 0, span))
            distance = float(np.linalg.norm(np.asarray(start) + direction * t / span - point))
            if distance < best[2] - 1e-6:
                best = (index, t, distance)
        return best[0], best[1]


def build_floor(layout: Layout, floor: int) -> FloorScene:
    """Floor ``floor`` of the building: the shared plan dressed with that floor's texts."""
    return _FloorDresser(layout, floor).build()
