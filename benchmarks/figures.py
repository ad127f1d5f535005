"""The figures of README.md and RESULTS.md, drawn from the results JSON already under benchmarks/results/
(nothing is measured again), and a screenshot of the service's page answering a photo.

    python benchmarks/figures.py                 # docs/img/{recall_stream,floor_belief,latency,stream_cost,scale}.png
    python benchmarks/figures.py --screenshot    # the same, and docs/img/page.png (Debian's chromium)
    python benchmarks/figures.py --smoke         # the same figures into SMOKE/results/figures, not docs/img

Each figure is one function taking the loaded JSON and returning a matplotlib figure; a results file that is
absent stops the script with its name and the command that makes it. The screenshot renders a small building
(``tiny``, keyframes 10 m apart), maps it with the default model, starts ``textinplace serve`` on 127.0.0.1
and drops one of its query photos on the page at ``/`` with Playwright.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from common import REPO, RESULTS, SMOKE_BUILDING, SMOKE_MODE, WORK, arguments, command, machine, synth_preset  # noqa: E402
from PIL import Image  # noqa: E402
from serving import start_service  # noqa: E402

INPUT = REPO / "benchmarks" / "results"
DOCS_IMG = REPO / "docs" / "img"
MAX_BYTES = 150_000
DEFAULT_FUSION = "both (default)"
DEV = "IE Tower dev, all 11 floors"
WALK_QUERY = "@18.58@-4.63@3@31.4@f3_walk013_034@.jpg"  # a demo walk that rides from floor 2 to floor 3

# results file -> the command that writes it
SOURCES = {
    "streams.json": "python benchmarks/streams.py --sets ie_tower,corridor,synthetic --synthetic runs/synth/demo-traj"
    " --lengths 4,16,all",
    "demo_walks_eval.json": "textinplace synth runs/synth/demo-traj --preset demo --seed 0 --trajectories && "
    "textinplace eval runs/synth/demo-traj --stream --json benchmarks/results/demo_walks_eval.json",
    "demo_walks_eval_heights.json": "textinplace eval runs/synth/demo-traj --stream --stream-heights --json "
    "benchmarks/results/demo_walks_eval_heights.json",
    "latency.json": "python benchmarks/latency.py --images 40 --det-sides 640,960",
    "stream_cost.json": "python benchmarks/stream_cost.py --synthetic runs/synth/demo-traj runs/synth/demo-traj-dense "
    "--coarse 480,320 --whole-walks",
    "scale.json": "python benchmarks/scale.py --size N --index flat|ivfpq|hnsw --json RUN.json (N = 10000, 100000,"
    " 1000000), then python benchmarks/scale.py --collect RUN.json ...",
}


def load(name: str, folder: Path = INPUT):
    """``folder/name`` parsed, or an exit that names the file and the command that makes it."""
    path = folder / name
    if not path.is_file():
        raise SystemExit(f"{path} is absent: make it with `{SOURCES[name]}`")
    return json.loads(path.read_text())


def recall_stream(streams: dict):
    """Recall@1 and @5 on IE Tower dev (212 queries), one frame against the default stream of 4, 16 and all
    earlier frames, in the authors' split and with the +-5 window (results/streams.json)."""
    rows = [r for r in streams["runs"] if r["set"] == DEV and r["fusion"] == DEFAULT_FUSION]
    protocols = ["split", "+-5 window"]
    lengths = ["4", "16", "all"]
    figure, axes = plt.subplots(1, 2, figsize=(8, 3.2), sharey=True)
    for axis, protocol in zip(axes, protocols):
        by_length = {str(r["length"]): r for r in rows if r["protocol"] == protocol}
        bars = [("one frame", by_length["4"]["rerank"], "#999999")]
        bars += [
            (f"stream of {n}", by_length[n]["stream"], colour)
            for n, colour in zip(lengths, ("#9ecae1", "#4292c6", "#08519c"))
        ]
        width = 0.8 / len(bars)
        for i, (label, recall, colour) in enumerate(bars):
            xs = [k + (i - (len(bars) - 1) / 2) * width for k in range(2)]
            values = [recall["R@1"], recall["R@5"]]
            axis.bar(xs, values, width, label=label, color=colour)
            for x, v in zip(xs, values):
                axis.text(x, v + 1, f"{v:.0f}", ha="center", fontsize=7)
        axis.set_xticks(range(2), ["R@1", "R@5"])
        axis.set_title(f"IE Tower dev, {protocol}", fontsize=10)
        axis.set_ylim(0, 100)
        axis.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("recall (%)")
    axes[1].legend(fontsize=7, loc="upper left")
    figure.tight_layout()
    return figure


def floor_belief(evaluation: dict, with_heights: dict, query: str = WALK_QUERY):
    """The floor belief after each frame of one rendered demo walk's stream that leaves the lift on another
    floor than it entered: as the stream sees it (results/demo_walks_eval.json's ``stream_posteriors``) and
    given the robot's height (results/demo_walks_eval_heights.json, ``eval --stream-heights``)."""
    floors = evaluation["floors"]
    figure, axes = plt.subplots(1, 2, figsize=(9, 2.8), sharey=True)
    for axis, result, title in (
        (axes[0], evaluation, "the camera alone"),
        (axes[1], with_heights, "with the robot's height"),
    ):
        entry = next(q for q in result["per_query"] if q["query"] == query)
        frames = [*entry["stream_frames"], entry["query"]]
        steps = range(len(frames))
        for floor, values in zip(floors, zip(*entry["stream_posteriors"])):  # floor -> one value per frame
            axis.plot(steps, values, marker="o", label=f"floor {floor}")
        labels = [
            f"floor {Path(f).name.split('@')[3]}\n{'query' if i == len(frames) - 1 else f'frame {i + 1}'}"
            for i, f in enumerate(frames)
        ]
        axis.set_xticks(list(steps), labels, fontsize=7)
        axis.set_ylim(0, 1.05)
        verdict = "right" if entry["stream_correct"] else "wrong"
        axis.set_title(f"{title} (true floor {entry['floor']}): stream {verdict}", fontsize=9)
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("P(floor)")
    axes[0].legend(fontsize=7, loc="center left")
    figure.tight_layout()
    return figure


def stream_cost(results: dict):
    """Stream R@1 against the CPU per frame of each read policy (results/stream_cost.json): IE Tower dev in
    both protocols and the rendered demo walks at 1.33 and at 4 frames a second (those measured); reading
    every frame and the default marked."""
    titles = {
        (DEV, "split"): "IE Tower dev, split",
        (DEV, "+-5 window"): "IE Tower dev, +-5 window",
        ("rendered walks demo-traj", "trajectories"): "rendered walks, 1.33 frames/s",
        ("rendered walks demo-traj-dense", "trajectories"): "rendered walks, 4 frames/s",
    }
    measured = {(r["set"], r["protocol"]) for r in results["runs"]}
    panels = [panel for panel in titles if panel in measured]
    figure, axes = plt.subplots(1, len(panels), figsize=(3.4 * len(panels), 3.4), squeeze=False)
    axes = axes[0]
    for axis, (name, protocol) in zip(axes, panels):
        rows = [r for r in results["runs"] if r["set"] == name and r["protocol"] == protocol]
        half = next(r["cpu_ms_mean"] for r in rows if r["policy"].startswith("always, in full")) / 2
        axis.axvline(half, color="#bbbbbb", linestyle="--", linewidth=0.8)
        axis.annotate(
            "half",
            (half, 0),
            xycoords=("data", "axes fraction"),
            fontsize=7,
            xytext=(2, 3),
            textcoords="offset points",
            color="#888888",
        )
        for row in rows:
            always, default = row["policy"].startswith("always, in full"), "the default" in row["policy"]
            colour = "#08519c" if default else "#d94801" if always else "#999999"
            axis.scatter(row["cpu_ms_mean"], row["stream_R@1"], s=40 if always or default else 18, color=colour)
            if always or default:
                label = "every frame in full" if always else "default: map gate, OpenVINO"
                axis.annotate(
                    label,
                    (row["cpu_ms_mean"], row["stream_R@1"]),
                    fontsize=7,
                    ha="right" if always else "left",
                    xytext=(-4, 6) if always else (6, -10),
                    textcoords="offset points",
                    color=colour,
                )
        axis.set_xlim(0.4 * half, 2.15 * half)
        axis.set_title(titles[name, protocol], fontsize=9)
        axis.set_xlabel("CPU ms per frame (one thread)", fontsize=8)
        axis.tick_params(labelsize=7)
    axes[0].set_ylabel("stream R@1 (the 3 s before a query)", fontsize=8)
    figure.suptitle("Read policies: answers against cost (grey: the other policies of the table)", fontsize=9)
    figure.tight_layout()
    return figure


def latency(results: dict):
    """Milliseconds per query by stage and in all, per image size, backbone and detector side
    (results/latency.json; an effnet query's two branches run side by side, so its total is about the
    slower one)."""
    runs = results["runs"]
    figure, axis = plt.subplots(figsize=(7, 1.2 + 0.3 * len(runs)))
    stages = [("extraction", "VPR branch (extraction)", "#6baed6"), ("sts", "text spotting", "#fd8d3c")]
    labels = [f"{r['images']}, {r['backbone']} {r['det_side']} px, {r.get('runtime', 'onnxruntime')}" for r in runs]
    height = 0.27
    for i, (stage, label, colour) in enumerate(stages):
        axis.barh(
            [y - height + i * height for y in range(len(runs))],
            [r["ms"][stage] for r in runs],
            height,
            label=label,
            color=colour,
        )
    axis.barh(
        [y + height for y in range(len(runs))],
        [r["total_ms"] for r in runs],
        height,
        label="whole query (wall)",
        color="#333333",
    )
    for y, r in enumerate(runs):
        axis.text(r["total_ms"] + 4, y + height, f"{r['total_ms']:.0f}", va="center", fontsize=7)
    axis.set_yticks(range(len(runs)), labels, fontsize=7)
    axis.invert_yaxis()
    axis.set_xlabel("ms per query (retrieval and re-ranking: under 1 ms)")
    axis.set_xlim(0, 1.12 * max(r["total_ms"] for r in runs))
    axis.legend(fontsize=7, ncol=3, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    axis.grid(axis="x", alpha=0.3)
    figure.tight_layout()
    return figure


def scale(rows: list[dict]):
    """Search time per query and index memory per image against the map's size, per index type, at each
    type's default settings (results/scale.json: IE Tower dev's descriptors plus synthetic distractors)."""
    kept = [
        r
        for r in rows
        if r["index"] == "flat" or (r["index_config"]["nprobe"], r["index_config"]["shortlist"]) == (64, 16)
    ]
    figure, (left, right) = plt.subplots(1, 2, figsize=(8, 3.2))
    for index, marker in (("flat", "o"), ("ivfpq", "s"), ("hnsw", "^")):
        points = sorted((r["size"], r["search_ms"], r["bytes_per_image"]) for r in kept if r["index"] == index)
        sizes = [p[0] for p in points]
        left.plot(sizes, [p[1] for p in points], marker=marker, label=index)
        right.plot(sizes, [p[2] for p in points], marker=marker, label=index)
    for axis, label in ((left, "search ms per query (K = 100, 1 thread)"), (right, "index bytes per image in memory")):
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel("images in the map")
        axis.set_ylabel(label, fontsize=8)
        axis.grid(alpha=0.3, which="both")
    left.legend(fontsize=7)
    figure.tight_layout()
    return figure


# figure name -> (function, its results files)
FIGURES = {
    "recall_stream": (recall_stream, "streams.json"),
    "floor_belief": (floor_belief, "demo_walks_eval.json", "demo_walks_eval_heights.json"),
    "latency": (latency, "latency.json"),
    "stream_cost": (stream_cost, "stream_cost.json"),
    "scale": (scale, "scale.json"),
}


def save_png(figure_or_image, path: Path, max_bytes: int = MAX_BYTES) -> int:
    """Write a matplotlib figure or a PIL image as a PNG of at most ``max_bytes`` (palette colours when the
    full-colour file is larger); its size in bytes."""
    if isinstance(figure_or_image, Image.Image):
        image = figure_or_image.convert("RGB")
    else:
        buffer = io.BytesIO()
        figure_or_image.savefig(buffer, format="png", dpi=110)
        plt.close(figure_or_image)
        image = Image.open(buffer).convert("RGB")
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path, optimize=True)
    for colours in (256, 128, 64):
        if path.stat().st_size <= max_bytes:
            break
        image.quantize(colours, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    size = path.stat().st_size
    if size > max_bytes:
        raise SystemExit(f"{path} is {size} bytes, over {max_bytes}")
    return size


def shown(path: Path) -> str:
    """``path`` relative to the repository where it lies inside it."""
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def draw(out: Path, input_dir: Path = INPUT) -> list[dict]:
    """Every figure of FIGURES into ``out``: name, file, source and size of each."""
    made = []
    for name, (function, *sources) in FIGURES.items():
        path = out / f"{name}.png"
        size = save_png(function(*(load(source, input_dir) for source in sources)), path)
        source = ", ".join(f"benchmarks/results/{source}" for source in sources)
        made.append({"name": name, "file": shown(path), "source": source, "bytes": size})
        print(f"wrote {path} ({size} bytes) from {source}")
    return made


def screenshot_query(building: Path) -> Path:
    """The first query of ``building`` (by name) on its top floor whose rendered ground truth shows a legible
    room number of that floor (three digits, the first the floor's): a photo the page answers by its plate."""
    from textinplace.evaluation.spotting import read_icdar_gt

    queries = sorted((building / "queries").iterdir())
    top = max(int(q.name.split("@")[3]) for q in queries)
    for query in (q for q in queries if int(q.name.split("@")[3]) == top):
        words = [b.text for b in read_icdar_gt(building / "gts" / "queries" / f"{query.stem}.txt") if not b.dont_care]
        if any(w.isdigit() and len(w) == 3 and w[0] == str(top) for w in words):
            return query
    return queries[0]


def screenshot(out: Path, work: Path) -> dict:
    """``out/page.png``: the page at ``/`` of a service on a small rendered building, answering one of its
    query photos (Debian's chromium through Playwright, 1000 px wide)."""
    from playwright.sync_api import sync_playwright

    from textinplace.api import build_map
    from textinplace.config import ModelConfig
    from textinplace.demo import ensure_building

    chromium = shutil.which("chromium")
    if chromium is None:
        raise SystemExit("the screenshot needs Debian's chromium (apt-get install chromium; ./run.sh setup does)")
    building = ensure_building(SMOKE_BUILDING if SMOKE_MODE else work / "building-smoke-0", synth_preset("smoke"), 0)
    model = ModelConfig()
    map_dir = work / f"page-map-{model.fingerprint()}"  # one per model: a map of an older default is not reused
    build_map(building / "database", map_dir, model, progress=False)  # resumes: nothing to do once built
    query = screenshot_query(building)
    process, url = start_service(map_dir, 1, work / "serve.log")  # benchmarks/serving.py's, on 127.0.0.1
    try:
        with sync_playwright() as playwright:
            png = page_png(playwright, chromium, url, query)
    finally:
        process.terminate()
        process.wait(timeout=30)
    path = out / "page.png"
    size = save_png(Image.open(io.BytesIO(png)), path)
    print(f"wrote {path} ({size} bytes): {query.name} answered by the service on {map_dir}")
    return {"name": "page", "file": shown(path), "query": query.name, "bytes": size}


def page_png(playwright, chromium: str, url: str, query: Path) -> bytes:
    """The page at ``url``/ after ``query`` was picked in it and its answers drawn, 1000 px wide (PNG bytes)."""
    browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
    try:
        page = browser.new_page(viewport={"width": 1000, "height": 900})
        page.goto(url + "/")
        page.set_input_files("#file", str(query))
        page.wait_for_selector("#floor", timeout=120_000)
        page.wait_for_function("document.querySelectorAll('figure.candidate canvas').length >= 3", timeout=120_000)
        page.wait_for_timeout(500)  # the thumbnails' boxes are drawn once their images load
        return page.screenshot(full_page=True)
    finally:
        browser.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DOCS_IMG, help="folder of the PNGs (docs/img)")
    parser.add_argument("--input", type=Path, default=INPUT, help="folder of the results JSON (benchmarks/results)")
    parser.add_argument("--screenshot", action="store_true", help="also take page.png (needs Debian's chromium)")
    args = arguments(parser, out=RESULTS / "figures")
    if SMOKE_MODE and args.out.resolve() == DOCS_IMG.resolve():
        raise SystemExit("--smoke writes under SMOKE/results, never into docs/img")
    made = draw(args.out, args.input)
    if args.screenshot:
        made.append(screenshot(args.out, WORK / "page"))
    RESULTS.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine(), "command": command(), "figures": made}
    (RESULTS / "figures.json").write_text(json.dumps(payload, indent=1))


if __name__ == "__main__":
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    main()
