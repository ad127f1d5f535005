"""A training set of many synthetic buildings: each one's database run, its variation drawn from its index.

``render_training_set(out, buildings=N, preset="demo")`` renders buildings ``0 .. N-1`` into
``OUT/b0000``, ``OUT/b0001``, ... (each atomically, by :func:`~textinplace.synth.generate`; finished ones are
skipped on a rerun, so an interrupted set resumes at the building it stopped in) and writes
``OUT/trainset.json`` (the preset, the seeds and each building's varied parameters). Only the database run
is rendered: training classes come from its poses (:func:`textinplace.training.pose_samples`), so neither
the query run nor the detector pass is needed.

Building ``i`` uses layout seed ``SEED_BASE + i`` (never a benchmark's seed 0 or train_synth.py's 7) and a
variation of the preset (``FLOORS`` floors of ``IMAGE_SIZE`` views) drawn from a generator seeded by ``i``
alone: floor-plan shape, corridor width and
lengths, lobby, ceiling, door and light spacing, posters, people and clutter, camera height, field of view,
and the database's camera effects (pitch/roll jitter, exposure, blur, noise, JPEG quality, light level).
Fonts and wall textures follow the layout seed. The same index gives the same building everywhere.
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from textinplace.atomic import write_atomically
from textinplace.synth.config import SynthConfig, resolve_config
from textinplace.synth.dataset import generate
from textinplace.synth.textures import string_seed

TRAINSET_VERSION = "textinplace.synth.trainset/1"
MANIFEST = "trainset.json"
SEED_BASE = 1000
DATABASE_SPACING_M = 0.75  # train_synth.py's spacing: pose classes of 3 m x 90 degrees hold 4+ views
# Two floors (the preset's others repeat the layout) at 16:9 like phone video: the frozen M1 that turns each
# image into training features runs at the detector's side (960 px), so a 640x480 view costs it 960x736
# pixels and a 640x360 one 960x544: M1, not the renderer, is what a training image costs.
FLOORS = 2
IMAGE_SIZE = (640, 360)


def _scaled(span: tuple[float, float], factor: float) -> tuple[float, float]:
    return (round(span[0] * factor, 2), round(span[1] * factor, 2))


def building_variation(preset: str | SynthConfig, index: int) -> tuple[SynthConfig, int]:
    """The configuration and layout seed of building ``index`` of a training set over ``preset``."""
    if index < 0:
        raise ValueError(f"building index must be >= 0, got {index}")
    base = resolve_config(preset)
    rng = np.random.default_rng(string_seed("trainset", TRAINSET_VERSION, index))
    width = rng.uniform(1.8, 3.4)
    blur = rng.uniform(0.0, 1.5)
    exposure = rng.uniform(0.0, 0.3)
    config = replace(
        base,
        name=f"{base.name}-train{index:04d}",
        database_spacing_m=DATABASE_SPACING_M,
        floors=min(FLOORS, base.floors),
        image_size=IMAGE_SIZE,
        shapes=(str(rng.choice(["I", "L", "T"])),),
        corridor_width_m=(round(width - 0.15, 2), round(width + 0.15, 2)),
        main_corridor_m=_scaled(base.main_corridor_m, rng.uniform(0.7, 1.3)),
        branch_corridor_m=_scaled(base.branch_corridor_m, rng.uniform(0.7, 1.3)),
        lobby_width_m=_scaled(base.lobby_width_m, rng.uniform(0.8, 1.2)),
        lobby_depth_m=_scaled(base.lobby_depth_m, rng.uniform(0.8, 1.2)),
        ceiling_height_m=round(rng.uniform(2.6, 3.6), 2),
        door_spacing_m=_scaled(base.door_spacing_m, rng.uniform(0.75, 1.4)),
        light_spacing_m=round(rng.uniform(2.5, 5.0), 2),
        unique_notices=int(rng.integers(1, 6)),
        people_per_10m=round(rng.uniform(0.0, 2.0), 2),
        clutter_per_10m=round(rng.uniform(0.3, 2.5), 2),
        camera_height_m=round(rng.uniform(1.3, 1.8), 2),
        hfov_deg=round(rng.uniform(65.0, 90.0), 1),
        database_tilt_jitter_deg=round(rng.uniform(0.0, 6.0), 1),
        database_exposure=(round(1.0 - exposure, 2), round(1.0 + exposure, 2)),
        database_blur_sigma_px=(0.0, round(blur, 2)),
        database_noise_sigma=round(rng.uniform(0.5, 4.0), 2),
        database_jpeg_quality=int(rng.integers(60, 96)),
        database_light_scale=_scaled((1.0, 1.0), rng.uniform(0.7, 1.2)),
    )
    return config, SEED_BASE + index


def building_folders(root: str | Path) -> list[Path]:
    """The finished buildings of a training set (``b*/`` with a ``meta.json``), in index order."""
    return sorted(p for p in Path(root).glob("b[0-9][0-9][0-9][0-9]") if (p / "meta.json").is_file())


def render_training_set(
    out_dir: str | Path, buildings: int, preset: str | SynthConfig = "demo", progress: bool = True
) -> dict[str, Any]:
    """Render buildings ``0 .. buildings - 1`` of the training set into ``out_dir`` (skipping finished ones);
    returns the manifest written to ``out_dir/trainset.json``.

    Raises:
        RenderUnavailable: no headless OpenGL context.
    """
    if buildings < 1:
        raise ValueError(f"buildings must be >= 1, got {buildings}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for index in tqdm(range(buildings), desc="buildings", unit="building", disable=not progress):
        config, seed = building_variation(preset, index)
        folder = out / f"b{index:04d}"
        if not (folder / "meta.json").is_file():
            generate(folder, config, seed=seed, progress=progress, overwrite=True, queries=False)
        meta = json.loads((folder / "meta.json").read_text())
        entries.append(
            {
                "folder": folder.name,
                "seed": seed,
                "database": meta["counts"]["total"]["database"],
                "config": asdict(config),
            }
        )
    manifest = {
        "generator": TRAINSET_VERSION,
        "preset": resolve_config(preset).name,
        "buildings": entries,
        "images": sum(e["database"] for e in entries),
    }
    text = json.dumps(manifest, indent=1) + "\n"
    write_atomically(out / MANIFEST, lambda tmp: Path(tmp).write_text(text))
    return manifest
