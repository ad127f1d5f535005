"""Synthetic Maze-with-Text-like buildings: repetitive floors that differ in their text, rendered on a CPU.

``generate(out_dir, preset="demo", seed=0)`` writes a dataset in the evaluation layout (database/,
queries/, ICDAR 2015 text ground truth in gts/, counts.csv, meta.json; with ``with_trajectories(preset)``
the query run is walked: stream/ frames and streams.csv); ``cut_panorama`` cuts real
equirectangular captures into the same four 90-degree views.
"""

from textinplace.synth.building import FloorScene, Layout, build_floor, make_layout
from textinplace.synth.config import (
    GENERATOR_VERSION,
    PRESETS,
    SynthConfig,
    TrajectoryConfig,
    resolve_config,
    with_trajectories,
)
from textinplace.synth.dataset import counts_table, generate
from textinplace.synth.panorama import cut_panorama
from textinplace.synth.render import Renderer, RenderUnavailable

__all__ = [
    "GENERATOR_VERSION",
    "PRESETS",
    "FloorScene",
    "Layout",
    "RenderUnavailable",
    "Renderer",
    "SynthConfig",
    "TrajectoryConfig",
    "build_floor",
    "counts_table",
    "cut_panorama",
    "generate",
    "make_layout",
    "resolve_config",
    "with_trajectories",
]
