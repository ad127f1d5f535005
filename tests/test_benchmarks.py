"""Every benchmark script runs end to end in its smoke mode (``--smoke``: tiny data made from one small
rendered building, benchmarks/common.py), so a script that no longer runs fails here. Each run takes 4 to 36 s
(serving.py the longest), the module about 6 min on the shared 2-core development machine (load average
6-7; 7 min at 8)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# script and its arguments (RESULTS: the run's results folder) -> (the results file it writes under
# TEXTINPLACE_RESULTS, top-level keys it must hold)
RUNS: dict[str, tuple[str, set[str]]] = {
    "bridge.py": ("bridge.json", {"machine", "split", "runs", "training_history"}),
    "bridge.py --overhead 1": ("bridge_overhead.json", {"machine", "threads", "runs"}),
    "coarse_to_fine.py": ("coarse_to_fine.json", {"machine", "runs", "load_average"}),
    "corridor.py": ("corridor.json", {"machine", "runs"}),
    "detector_graph.py": ("detector_graph.json", {"machine", "load_average", "files"}),
    "figures.py": ("figures.json", {"machine", "command", "figures"}),
    "icdar2015.py": ("icdar2015.json", {"machine", "runs"}),
    "ie_tower.py": ("ie_tower.json", {"machine", "runs"}),
    "indexing.py": ("indexing.json", {"machine", "images", "runs", "phases", "command"}),
    "latency.py": ("latency.json", {"machine", "runs"}),
    "ray_throughput.py": ("ray_throughput.json", {"machine", "runs"}),
    "recognizer_finetune.py": ("recognizer_finetune.json", {"machine", "shipped_accuracy", "runs"}),
    "rerank_variants.py": ("rerank_variants.json", {"machine", "dataset", "runs"}),
    "scale.py": ("scale_smoke.json", {"machine", "size", "recall", "recall_flat", "removal"}),
    "runtimes.py": ("runtimes.json", {"machine", "input", "runs", "cpu_flags"}),
    "serving.py": ("serving.json", {"machine", "map_images", "levels", "cli_seconds", "memory_peak_mb"}),
    "serving_streams.py": ("serving_streams.json", {"machine", "map_images", "walks", "phases", "command"}),
    "stream_cost.py": ("stream_cost.json", {"machine", "runs", "load_average", "command"}),
    "streams.py": ("streams.json", {"machine", "stream_config", "tune_grid", "sweep", "runs"}),
    "synthetic.py": ("synthetic_smoke.json", {"machine", "preset", "render_s", "runs"}),
    "text_gate.py": ("text_gate.json", {"machine", "frames", "full_read_cpu_ms", "runs"}),
    "text_diff.py": ("text_diff.json", {"machine", "images_compared", "images_changed", "added", "dropped"}),
    "text_settings.py": ("text_settings.json", {"machine", "runs"}),
    "text_speed.py": ("text_speed.json", {"machine", "load_before", "phases", "runs"}),
    "train_buildings.py --quiet": ("train_buildings.json", {"machine", "runs", "shipped", "effnet_gem"}),
    "train_ie_tower.py --quiet": ("train_ie_tower.json", {"effnet/gem/s0", "effnet/boq-small/s0"}),
    "train_ie_tower.py --quiet --evaluate ppocr-boq-small-ietower": ("train_ie_tower.json", {"evaluate"}),
    "train_synth.py --quiet --work RESULTS": ("synth_results.json", {"synth/s0", "synth+ie/s0"}),
    "vpr_runtime.py": ("vpr_runtime.json", {"machine", "export_s", "torch_ms", "onnxruntime_ms", "max_abs_diff"}),
}
# not a script / its smoke run is tests/test_bags.py's
ELSEWHERE = {"common.py", "recordings.py"}


@pytest.fixture(scope="session")
def smoke_env(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The environment of the smoke runs, the stand-in data made once for all of them."""
    env = dict(os.environ, TEXTINPLACE_SMOKE=str(tmp_path_factory.mktemp("smoke")), TEXTINPLACE_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    command = [sys.executable, "-c", "import common; common.make_smoke_data()"]
    made = subprocess.run(command, cwd=REPO / "benchmarks", env=env, capture_output=True, text=True)
    if "RenderUnavailable" in made.stderr:
        pytest.skip(f"the smoke building needs a headless OpenGL (EGL) context: {made.stderr[-300:]}")
    assert made.returncode == 0, made.stderr[-3000:]
    return env


def test_every_script_has_a_smoke_run() -> None:
    scripts = {p.name for p in (REPO / "benchmarks").glob("*.py")} - ELSEWHERE
    assert scripts == {run.split()[0] for run in RUNS}


@pytest.mark.parametrize("run", sorted(RUNS))
def test_smoke(run: str, smoke_env: dict[str, str], tmp_path: Path) -> None:
    script, *arguments = run.replace("RESULTS", str(tmp_path)).split()
    env = dict(smoke_env, TEXTINPLACE_RESULTS=str(tmp_path))
    done = subprocess.run(
        [sys.executable, f"benchmarks/{script}", "--smoke", *arguments],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    name, keys = RUNS[run]
    results = json.loads((tmp_path / name).read_text())
    assert keys <= set(results), sorted(results)


def test_figures_name_the_absent_results_file_and_its_command(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "benchmarks/figures.py", "--input", str(tmp_path), "--out", str(tmp_path / "img")],
        cwd=REPO,
        env=dict(os.environ, TEXTINPLACE_RESULTS=str(tmp_path)),
        capture_output=True,
        text=True,
    )
    assert done.returncode == 1 and not (tmp_path / "img").exists()
    assert f"{tmp_path / 'streams.json'} is absent" in done.stderr and "benchmarks/streams.py" in done.stderr


def test_figures_screenshot_of_the_page(smoke_env: dict[str, str], tmp_path: Path) -> None:
    """``figures.py --screenshot``: the page at / of a service on the smoke building, answering a photo."""
    if shutil.which("chromium") is None:
        pytest.skip("Debian's chromium is not installed")
    env = dict(smoke_env, TEXTINPLACE_RESULTS=str(tmp_path))
    command = [sys.executable, "benchmarks/figures.py", "--smoke", "--screenshot", "--out", str(tmp_path / "img")]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    made = {f["name"]: f for f in json.loads((tmp_path / "figures.json").read_text())["figures"]}
    assert set(made) == {"recall_stream", "floor_belief", "latency", "stream_cost", "scale", "page"}
    assert all(0 < f["bytes"] <= 150_000 for f in made.values())
    assert (tmp_path / "img" / "page.png").is_file()


def test_rerun_tables_names_scripts_and_options_that_exist(tmp_path: Path) -> None:
    """``rerun_tables.sh --dry-run`` prints the tables' commands: each script is there and takes each option."""
    env = dict(os.environ, TEXTINPLACE_WORK=str(tmp_path))
    done = subprocess.run(
        ["bash", "benchmarks/rerun_tables.sh", "--dry-run"], cwd=REPO, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    commands = [line.split(": ", 1)[1].split() for line in done.stdout.splitlines()]
    commands = [words for words in commands if words[0].endswith(".py")]
    assert len(commands) >= 10
    for script, *words in commands:
        source = (REPO / script).read_text()
        assert all(f'"{w}"' in source for w in words if w.startswith("--")), (script, words)
