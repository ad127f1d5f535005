"""The embedded default job: render the demo building once, map it, evaluate it, write a report."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from textinplace.config import Config
from textinplace.evaluation.report import write_report
from textinplace.evaluation.run import evaluate

DEMO_RECALLS = (1, 2, 3, 5, 10, 20)


def ensure_building(
    out: Path, preset: str, seed: int, trajectories: bool = False, frame_spacing_m: float | None = None
) -> Path:
    """The synthetic building at ``out`` (rendered unless a complete one is already there); with
    ``trajectories`` its query run is walked (stream/ frames and streams.csv), ``frame_spacing_m`` apart
    (None: the walks' default; :meth:`~textinplace.synth.config.TrajectoryConfig.at_spacing`).

    Raises:
        ValueError: ``out`` holds a building with walks where none are asked for, or the other way round;
            a frame spacing without walks.
    """
    if frame_spacing_m is not None and not trajectories:
        raise ValueError("a frame spacing is for walked query runs: ask for trajectories too")
    if (out / "meta.json").is_file():
        if trajectories != (out / "streams.csv").is_file():
            kind = "without" if trajectories else "with"
            raise ValueError(f"{out} holds a building {kind} walks (streams.csv); choose another folder")
        return out
    from textinplace.synth import generate, with_trajectories
    from textinplace.synth.config import TrajectoryConfig
    from textinplace.text.spotter import PPOCRDetector, finds_text

    detector = PPOCRDetector(Config().model.det_side)  # onnxruntime: the same building on every CPU
    walks = TrajectoryConfig() if frame_spacing_m is None else TrajectoryConfig().at_spacing(frame_spacing_m)
    config = with_trajectories(preset, **asdict(walks)) if trajectories else preset
    generate(out, preset=config, seed=seed, has_text=lambda image: finds_text(detector, image))
    return out


def run_demo(out: str | Path = "runs/demo", preset: str = "demo", seed: int = 0, config: Config | None = None) -> dict:
    """Render (cached), evaluate with ``config`` and write ``results.json`` and ``report.html`` under ``out``."""
    out = Path(out)
    building = ensure_building(out / f"building-{preset}-{seed}", preset, seed)
    result = evaluate(building, config or Config(), recall_values=DEMO_RECALLS, cache_dir=out / "maps")
    (out / "results.json").write_text(json.dumps(result, indent=1))
    write_report(result, out / "report.html")
    return result
