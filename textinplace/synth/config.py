"""The one dataclass that sizes a synthetic building and its two runs, and the named presets."""

from __future__ import annotations

from dataclasses import dataclass, replace

GENERATOR_VERSION = "textinplace.synth/1"
# SynthConfig fields added after buildings were first rendered; their defaults leave the output as it was,
# and meta.json lists them only when they are set otherwise
ADDED_FIELDS = ("database_tilt_jitter_deg", "database_exposure", "database_blur_sigma_px", "database_light_scale")


@dataclass(frozen=True)
class TrajectoryConfig:
    """The query run rendered as continuous walks along the corridors, one forward-facing view per frame.

    A walk is ``frames_per_walk`` frames ``frame_spacing_m`` apart at ``walk_speed_mps``; the walks cover
    each floor's paths ``coverage`` times over. A share of them ride a lift or take the stairs halfway.
    Every ``query_every``-th frame (at least ``stream_length`` frames into its walk) is a query candidate;
    with ``query_needs_text`` only candidates that show text (the single-frame query selection) are kept.
    """

    frame_spacing_m: float = 0.75
    walk_speed_mps: float = 1.0
    frames_per_walk: int = 40
    coverage: float = 4.0
    transition_share: float = 0.4
    lift_share: float = 0.6
    lift_wait_s: float = 20.0
    lift_s_per_floor: float = 3.0
    stair_s_per_floor: float = 25.0
    portal_distance_m: float = 1.3
    yaw_wobble_deg: float = 4.0
    lateral_drift_m: float = 0.15
    stream_length: int = 4
    query_every: int = 5
    query_needs_text: bool = True
    people_clearance_m: float = 0.8

    def at_spacing(self, frame_spacing_m: float) -> TrajectoryConfig:
        """These walks with frames ``frame_spacing_m`` apart (a faster camera at the same walking speed):
        the walks, their query spacing and their streams keep their lengths in metres (``frames_per_walk``,
        ``query_every`` and ``stream_length`` scaled, rounded)."""
        if frame_spacing_m <= 0:
            raise ValueError(f"frame spacing {frame_spacing_m} m: expected a positive distance")
        scale = self.frame_spacing_m / frame_spacing_m
        return replace(
            self,
            frame_spacing_m=frame_spacing_m,
            frames_per_walk=max(2, round(self.frames_per_walk * scale)),
            query_every=max(1, round(self.query_every * scale)),
            stream_length=max(1, round(self.stream_length * scale)),
        )


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of a Maze-with-Text-like building and its database/query runs.

    Lengths are metres, angles degrees, ranges ``(low, high)`` drawn uniformly per building or per view.
    """

    name: str
    floors: int
    main_corridor_m: tuple[float, float]
    branch_corridor_m: tuple[float, float]
    database_spacing_m: float
    query_spacing_m: float
    first_floor: int = 1
    shapes: tuple[str, ...] = ("I", "L", "T")
    corridor_width_m: tuple[float, float] = (2.2, 2.8)
    ceiling_height_m: float = 3.0
    lobby_width_m: tuple[float, float] = (7.0, 9.0)
    lobby_depth_m: tuple[float, float] = (5.0, 7.0)
    door_spacing_m: tuple[float, float] = (3.6, 5.5)
    light_spacing_m: float = 3.5
    unique_notices: int = 3
    people_per_10m: float = 0.8
    clutter_per_10m: float = 1.2
    # camera and runs
    image_size: tuple[int, int] = (640, 480)
    hfov_deg: float = 90.0
    msaa_samples: int = 4
    camera_height_m: float = 1.6
    query_height_jitter_m: float = 0.12
    query_tilt_jitter_deg: float = 2.0
    query_offset_m: tuple[float, float] = (0.3, 1.0)
    wall_clearance_m: float = 0.4
    # post-processing
    database_jpeg_quality: int = 92
    database_noise_sigma: float = 1.0
    query_jpeg_quality: tuple[int, int] = (55, 85)
    query_exposure: tuple[float, float] = (0.7, 1.3)
    query_noise_sigma: tuple[float, float] = (2.0, 5.0)
    query_blur_sigma_px: tuple[float, float] = (0.0, 1.2)
    query_light_scale: tuple[float, float] = (0.7, 1.15)
    query_lights_off: float = 0.15
    # the database run's own camera effects, for training sets (neutral by default: no draw is made, so a
    # building that leaves them alone renders as it always did, and its meta.json omits them)
    database_tilt_jitter_deg: float = 0.0
    database_exposure: tuple[float, float] = (1.0, 1.0)
    database_blur_sigma_px: tuple[float, float] = (0.0, 0.0)
    database_light_scale: tuple[float, float] = (1.0, 1.0)
    # ground truth and query selection
    invisible_px: float = 2.0
    illegible_px: float = 6.0
    oblique_ratio: float = 0.35
    query_text_px: float = 8.0
    # the query run as continuous walks (None: keyframes of four views, as in Maze-with-Text)
    trajectory: TrajectoryConfig | None = None


PRESETS: dict[str, SynthConfig] = {
    "tiny": SynthConfig(
        name="tiny",
        floors=2,
        main_corridor_m=(14.0, 18.0),
        branch_corridor_m=(6.0, 8.0),
        database_spacing_m=5.0,
        query_spacing_m=6.5,
        lobby_width_m=(6.0, 7.0),
        lobby_depth_m=(4.5, 5.5),
        unique_notices=2,
    ),
    "demo": SynthConfig(
        name="demo",
        floors=3,
        main_corridor_m=(30.0, 38.0),
        branch_corridor_m=(12.0, 18.0),
        database_spacing_m=1.5,
        query_spacing_m=3.0,
    ),
    "full": SynthConfig(
        name="full",
        floors=5,
        main_corridor_m=(70.0, 90.0),
        branch_corridor_m=(35.0, 45.0),
        database_spacing_m=0.28,
        query_spacing_m=1.5,
        unique_notices=6,
    ),
}


def resolve_config(preset: str | SynthConfig, **overrides: object) -> SynthConfig:
    """The preset named ``preset`` (or ``preset`` itself) with ``overrides`` applied.

    Raises:
        ValueError: an unknown preset name.
    """
    if isinstance(preset, SynthConfig):
        config = preset
    elif preset in PRESETS:
        config = PRESETS[preset]
    else:
        raise ValueError(f"unknown preset '{preset}'; choose one of {', '.join(PRESETS)}")
    return replace(config, **overrides) if overrides else config


def with_trajectories(preset: str | SynthConfig, **knobs: object) -> SynthConfig:
    """The preset with its query run rendered as walks (:class:`TrajectoryConfig` ``knobs`` applied)."""
    return resolve_config(preset, trajectory=TrajectoryConfig(**knobs))
