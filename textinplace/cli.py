"""The ``textinplace`` command: a thin layer over :mod:`textinplace.api` and friends."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict, replace
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from textinplace.config import (
    Config,
    IndexConfig,
    ModelConfig,
    RerankConfig,
    ServiceConfig,
    StreamConfig,
    checked_runtime,
)

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Indoor place recognition that reads scene text.")
import_app = typer.Typer(no_args_is_help=True, help="Convert public datasets into the evaluation layout.")
app.add_typer(import_app, name="import")
map_app = typer.Typer(no_args_is_help=True, help="Work on a built map: convert, remove, replace, merge, its log.")
app.add_typer(map_app, name="map")
console = Console(width=None if sys.stdout.isatty() else 160)  # tables stay readable in logs
errors = Console(stderr=True)

Backbone = Annotated[str, typer.Option(help="ppocr (shared), effnet (separate models) or resnet50")]
Aggregator = Annotated[str, typer.Option(help="gem (training-free) or boq (needs a checkpoint)")]
Checkpoint = Annotated[str | None, typer.Option(help="VPR-branch checkpoint: a file or a shipped name")]
DetSide = Annotated[int, typer.Option(help="longer image side the text detector sees (px)")]
VprSide = Annotated[int, typer.Option(help="longer image side the VPR branch sees (effnet, resnet50)")]
DetRuntime = Annotated[
    str, typer.Option(help="what runs the text detector: openvino (bfloat16 where the CPU has it) or onnxruntime")
]
TopK = Annotated[int, typer.Option("--k", help="VPR candidates re-ranked by text")]
Filters = Annotated[str, typer.Option(help="comma-separated text filters, in order: digits, idf, llm")]
ScoreOpt = Annotated[str, typer.Option(help="text score: paper, chars or fuzzy")]
Confusions = Annotated[bool, typer.Option(help="read O/I/S/B as 0/1/5/8 inside number-like texts")]
IndexKind = Annotated[
    str | None,
    typer.Option("--index", help="map index: flat (exact), ivfpq or hnsw (compressed codes, exact re-ranking)"),
]
CodeBytes = Annotated[int, typer.Option(help="ivfpq/hnsw: bytes of PQ code per image")]
ReadPolicy = Annotated[
    str,
    typer.Option(
        help="streams: when a frame is read: map (where the map shows a number near), always, every, belief, "
        "map-belief (where the map shows a number and the belief is unsure)"
    ),
]
ReadInterval = Annotated[
    float, typer.Option(help="streams: seconds a read frame's texts stand before another frame is read (0: none)")
]
ReadCarry = Annotated[
    bool, typer.Option(help="streams: take over the last read frame's lines where seen again (optical flow)")
]
ReadLineWidth = Annotated[
    int,
    typer.Option(
        help="streams: the narrowest recogniser input a text line is read at (320: padded as rapidocr and the map "
        "read it; less: a door plate at about its own width, cheaper but it reads differently: at 128 the "
        "measured streams lost 1-3 answers)"
    ),
]
ReadAhead = Annotated[
    str,
    typer.Option(
        help="streams: a read frame's text branch beside its VPR branch: off, decide (from the last frame's "
        "retrieval: the answers change), start (when the last frame's would read; its own decides: CPU for latency)"
    ),
]
StreamLength = Annotated[
    str, typer.Option(help="frames before each query in streams.csv: a number (0: no streams) or all (the walk so far)")
]

DEFAULTS = ModelConfig()
RERANK = RerankConfig()
INDEX = IndexConfig()
STREAM = StreamConfig()
DEFAULT_FILTERS = ",".join(RERANK.filters)


@app.callback()
def main(
    threads: Annotated[
        int | None,
        typer.Option(min=1, help="threads for the networks (default 1: it holds up when other jobs share the cores)"),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(min=1, help="processes that extract images when a map is built (default: one per core)"),
    ] = None,
) -> None:
    """Indoor place recognition that reads scene text."""
    if threads:
        os.environ["TEXTINPLACE_THREADS"] = str(threads)
    if workers:
        os.environ["TEXTINPLACE_WORKERS"] = str(workers)


def _model(
    backbone: str, aggregator: str, checkpoint: str | None, det_side: int, vpr_side: int, det_runtime: str
) -> ModelConfig:
    try:
        checked_runtime(det_runtime, "detector runtime")
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--det-runtime") from None
    return ModelConfig(
        backbone=backbone,
        aggregator=aggregator,
        checkpoint=checkpoint,
        det_side=det_side,
        vpr_side=vpr_side,
        det_runtime=det_runtime,
    )


def _index(kind: str | None, code_bytes: int) -> IndexConfig | None:
    return None if kind is None else _run(IndexConfig, kind=kind, code_bytes=code_bytes)


def _filters(filters: str) -> tuple[str, ...]:
    return tuple(f.strip() for f in filters.split(",") if f.strip())


def _rerank(k: int, filters: str, score: str, fix_confusions: bool) -> RerankConfig:
    return RerankConfig(top_k=k, filters=_filters(filters), score=score, fix_confusions=fix_confusions)


def _stream(read_policy: str, read_interval: float, read_carry: bool, read_ahead: str, line_width: int) -> StreamConfig:
    """``--read-policy``, ``--read-interval``, ``--read-carry``, ``--read-ahead``, ``--read-line-width``: the
    stream settings (bad values: a clear error)."""
    return StreamConfig(
        read_policy=read_policy,
        read_interval_s=read_interval,
        read_carry=read_carry,
        read_ahead=read_ahead,
        read_line_width=line_width,
    )


def _stream_length(value: str) -> int | None:
    """``--stream-length``: a number of frames, or ``all`` (None)."""
    if value.strip().lower() == "all":
        return None
    try:
        return int(value)
    except ValueError:
        raise typer.BadParameter(f"'{value}': give a number of frames or all", param_hint="--stream-length") from None


def _fail(error: Exception) -> None:
    errors.print(f"[red]error:[/red] {error}", markup=True, highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _run(call, *args, **kwargs):
    """Call ``call``; a user error (bad input, missing file) becomes a one-line message and exit code 2."""
    try:
        return call(*args, **kwargs)
    except (ValueError, FileNotFoundError, NotADirectoryError) as error:
        _fail(error)


@app.command()
def index(
    images_dir: Path,
    map_dir: Path,
    backbone: Backbone = DEFAULTS.backbone,
    aggregator: Aggregator = DEFAULTS.aggregator,
    checkpoint: Checkpoint = None,
    det_side: DetSide = DEFAULTS.det_side,
    vpr_side: VprSide = DEFAULTS.vpr_side,
    det_runtime: DetRuntime = DEFAULTS.det_runtime,
    skip_bad: Annotated[bool, typer.Option(help="skip unreadable images with a warning")] = False,
    index_kind: IndexKind = None,
    code_bytes: CodeBytes = INDEX.code_bytes,
    ray: Annotated[bool, typer.Option("--ray", help="extract on Ray (a local runtime unless --ray-address)")] = False,
    ray_address: Annotated[
        str | None, typer.Option(help="a Ray cluster to extract on (ray://HOST:10001, or auto); implies --ray")
    ] = None,
    workers: Annotated[int, typer.Option(help="--ray: extraction actors (one Extractor each)")] = 2,
    building: Annotated[
        str | None, typer.Option(help="the building of these images (another than the map's: a map of several)")
    ] = None,
) -> None:
    """Index IMAGES_DIR (files named @x@y@floor@heading@name@.jpg) into the map MAP_DIR; resumes."""
    model = _model(backbone, aggregator, checkpoint, det_side, vpr_side, det_runtime)
    index_config = _index(index_kind, code_bytes)
    if not ray and ray_address is None:
        from textinplace.api import build_map

        store = _run(build_map, images_dir, map_dir, model, skip_bad=skip_bad, index=index_config, building=building)
    else:
        from textinplace.distributed import build_map_on_ray

        store = _run(
            build_map_on_ray,
            images_dir,
            map_dir,
            model,
            ray_address,
            workers,
            skip_bad,
            index_config,
            building=building,
        )
    console.print(f"{map_dir}: {len(store)} images, index {store.index.config.kind}, fingerprint {store.fingerprint}")


@map_app.command("convert")
def map_convert(map_dir: Path, index_kind: IndexKind = INDEX.kind, code_bytes: CodeBytes = INDEX.code_bytes) -> None:
    """Rebuild MAP_DIR's index as another type from its stored descriptors (nothing is extracted)."""
    from textinplace.api import convert_map

    store = _run(convert_map, map_dir, _index(index_kind, code_bytes))
    console.print(f"{map_dir}: {len(store)} images, index {store.index.config}")


@map_app.command("remove")
def map_remove(
    map_dir: Path,
    keys: Annotated[list[str] | None, typer.Argument(help="map keys to remove")] = None,
    where: Annotated[
        str | None, typer.Option(help='and the images matching e.g. "floor=3", "key=run1/*", "floor=2,3 and key=a*"')
    ] = None,
    older_than: Annotated[
        datetime | None, typer.Option(help="and the images added before this date (UTC), by the map's log")
    ] = None,
) -> None:
    """Remove images from MAP_DIR: by key, --where, --older-than (each given selects; all at once, logged)."""
    from textinplace.mapstore import MapStore

    store = _run(MapStore.open, map_dir)
    chosen = set(keys or ())
    if where is not None or older_than is not None:
        chosen |= set(_run(store.select, where, older_than))
    if not chosen:
        _fail(ValueError(f"{map_dir}: nothing to remove; name keys, or --where / --older-than that match images"))
    _run(store.remove, chosen)
    console.print(f"{map_dir}: removed {len(chosen)} images, {len(store)} left")


@map_app.command("replace")
def map_replace(
    map_dir: Path,
    new_run: Path,
    floor: Annotated[int, typer.Option(help="the floor the new run re-maps")],
    area: Annotated[str | None, typer.Option(help="x0,y0,x1,y1 (m): only this part of the floor")] = None,
    skip_bad: Annotated[bool, typer.Option(help="skip unreadable images with a warning")] = False,
    building: Annotated[str | None, typer.Option(help="in a map of several buildings: the one re-mapped")] = None,
) -> None:
    """Re-map a place: MAP_DIR's images on --floor (in --area) go, NEW_RUN's images come, in one transaction."""
    from textinplace.maplife import replace_run

    bounds = _run(_area, area) if area else None
    removed, added = _run(replace_run, map_dir, new_run, floor, bounds, skip_bad, building=building)
    console.print(
        f"{map_dir}: floor {floor}{f' {bounds}' if bounds else ''}: {len(removed)} removed, {len(added)} added"
    )


def _area(text: str) -> tuple[float, float, float, float]:
    values = [float(v) for v in text.split(",")]
    if len(values) != 4 or values[0] > values[2] or values[1] > values[3]:
        raise ValueError(f"--area {text!r}: expected x0,y0,x1,y1 with x0 <= x1 and y0 <= y1 (metres)")
    return values[0], values[1], values[2], values[3]


@map_app.command("merge")
def map_merge(maps: Annotated[list[Path], typer.Argument(help="MAP_A MAP_B ... OUT")]) -> None:
    """Merge maps of one model into a new map OUT: runs of one building, or maps of several named buildings
    (a map of several buildings: a key two buildings share gets its building's name in front, BUILDING/KEY)."""
    from textinplace.mapstore import merge_maps

    if len(maps) < 3:
        _fail(ValueError("give the maps to merge and the new map's folder: MAP_A MAP_B OUT"))
    store = _run(merge_maps, maps[:-1], maps[-1])
    console.print(f"{maps[-1]}: {len(store)} images from {len(maps) - 1} maps, index {store.index.config.kind}")


@map_app.command("compact")
def map_compact(map_dir: Path) -> None:
    """Drop removed images' descriptors from MAP_DIR's index now (a removal does it past a fifth)."""
    from textinplace.mapstore import MapStore

    store = _run(MapStore.open, map_dir)
    removed = len(store.index.removed)
    _run(store.compact)
    console.print(f"{map_dir}: {removed} removed positions dropped, {len(store)} images")


@map_app.command("building")
def map_building(map_dir: Path, name: Annotated[str | None, typer.Argument(help="the name to give")] = None) -> None:
    """Show or set the building MAP_DIR is of (its poses' frame is BUILDING/map when served)."""
    from textinplace.mapstore import MapStore

    store = _run(MapStore.open, map_dir)
    if name is not None:
        _run(store.set_building, name)
    named = store.building or (", ".join(store.buildings) if store.buildings else "(not named)")
    console.print(f"{map_dir}: building {named}")


@map_app.command("log")
def map_log(
    map_dir: Path, as_json: Annotated[bool, typer.Option("--json", help="print JSON (every key)")] = False
) -> None:
    """Every change to MAP_DIR: what was added or removed, when, by which command."""
    from textinplace.mapstore import MapStore

    changes = _run(MapStore.open, map_dir).log()
    if as_json:
        print(json.dumps([asdict(c) for c in changes], indent=1))
        return
    table = Table(title=f"{map_dir}: {len(changes)} changes")
    for column in ("#", "time (UTC)", "action", "images", "keys", "command"):
        table.add_column(column)
    for c in changes:
        shown = ", ".join(c.keys[:3]) + (f" (+{len(c.keys) - 3})" if len(c.keys) > 3 else "")
        table.add_row(str(c.id), c.time, c.action, str(len(c.keys)), shown, c.command)
    console.print(table)


@app.command()
def localize(
    map_dir: Path,
    images: list[Path],
    top: Annotated[int, typer.Option(help="answers shown per image")] = 5,
    k: TopK = RERANK.top_k,
    filters: Filters = DEFAULT_FILTERS,
    score: ScoreOpt = RERANK.score,
    fix_confusions: Confusions = RERANK.fix_confusions,
    stream: Annotated[
        bool, typer.Option("--stream", help="IMAGES is one stream: an ordered folder or a video; fuse its frames")
    ] = False,
    step: Annotated[float, typer.Option(help="--stream: seconds between frames (folder) or sampled (video)")] = 1.0,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of a table")] = False,
    image_topic: Annotated[str | None, typer.Option(help="a bag: its image topic")] = None,
    pose_topic: Annotated[str | None, typer.Option(help="a bag: its ground-truth poses (scores the run)")] = None,
    tf: Annotated[tuple[str, str] | None, typer.Option(help="a bag: PARENT CHILD ground truth from /tf")] = None,
    max_gap: MaxGap = 0.1,
    out: Annotated[
        Path | None, typer.Option(help="a bag: write the answers as a ROS 2 bag (.mcap, .db3, folder)")
    ] = None,
    reset_gap: Annotated[
        float | None, typer.Option(help="a bag: start the stream over after a pause this long (s)")
    ] = None,
    height_from_poses: Annotated[
        bool,
        typer.Option(
            help="a bag: each frame's pose z (--pose-topic, --tf: the robot's odometry) is the camera's "
            "height: a lift ride moves the floor belief by the floors it climbed (--floor-height per floor)"
        ),
    ] = False,
    threshold: Annotated[float, typer.Option(help="ground truth: correct within this many metres")] = 10.0,
    camera_yaw: CameraYaw = 0.0,
    floor: FloorOpt = None,
    floor_height: Annotated[float | None, typer.Option(help="ground truth and answers: metres per floor")] = None,
    floors: FloorsCsv = None,
    read_policy: ReadPolicy = STREAM.read_policy,
    read_interval: ReadInterval = STREAM.read_interval_s,
    read_carry: ReadCarry = STREAM.read_carry,
    read_ahead: ReadAhead = STREAM.read_ahead,
    read_line_width: ReadLineWidth = STREAM.read_line_width,
) -> None:
    """Where was each IMAGE taken? The top answers from MAP_DIR with poses, floors and matched texts.

    With --stream, IMAGES is one folder of frames (in name order), one video file, or one ROS bag (a .bag,
    a ROS 2 bag folder, a .db3/.mcap file; --image-topic), and each frame is answered with the floor
    belief and texts carried over from the frames before it."""
    from textinplace.api import Localizer
    from textinplace.recordings.bags import is_bag

    localizer = _run(
        Localizer,
        map_dir,
        _rerank(k, filters, score, fix_confusions),
        _run(_stream, read_policy, read_interval, read_carry, read_ahead, read_line_width),
    )
    if stream and len(images) == 1 and is_bag(images[0]):
        truth = pose_topic or tf
        options = {
            "camera_yaw_deg": camera_yaw,
            "threshold_m": threshold,
            "reset_gap_s": reset_gap,
            "top": top,
            "heights": height_from_poses,
        }
        if floor_height is not None:
            options["floor_height_m"] = floor_height
        ground_truth = _run(_floors, floor, floor_height, floors) if truth else None
        _localize_bag(localizer, images[0], (image_topic, pose_topic, tf, max_gap), out, ground_truth, options, as_json)
        return
    if stream:
        _localize_stream(localizer, images, top, step, as_json)
        return
    if any(is_bag(image) for image in images):
        _fail(ValueError("a bag is a stream of frames: localise it with --stream --image-topic TOPIC"))
    answers = [_run(localizer.localize, image, top) for image in images]
    if as_json:
        print(json.dumps([a.to_dict() for a in answers], indent=2))
        return
    for answer in answers:
        table = Table(title=f"{answer.query}  texts: {', '.join(answer.query_texts) or '-'}")
        for column in ("rank", "vpr rank", "floor", "x", "y", "heading", "text score", "matched", "image"):
            table.add_column(column)
        for c in answer.candidates:
            heading = "-" if c.pose.heading is None else f"{c.pose.heading:.0f}"
            table.add_row(
                str(c.rank + 1),
                str(c.vpr_rank + 1),
                str(c.pose.floor),
                f"{c.pose.x:.1f}",
                f"{c.pose.y:.1f}",
                heading,
                f"{c.text_score:.2f}",
                ", ".join(c.matched_texts),
                c.key,
            )
        console.print(table)


def _localize_stream(localizer, sources: list[Path], top: int, step: float, as_json: bool) -> None:
    """One fused answer per frame of the stream in ``sources`` (one folder or one video)."""
    from textinplace.images import read_frames
    from textinplace.stream import Stream

    if len(sources) != 1:
        _fail(ValueError(f"--stream takes one folder or video, got {len(sources)} paths"))
    stream = Stream(localizer)
    table = Table(title=f"{sources[0]}: one answer per frame, fused over the stream")
    for column in ("frame", "t (s)", "floor", "belief", "confidence", "texts", "carried from", "top image"):
        table.add_column(column)
    answers = []
    try:
        for name, seconds, frame in read_frames(sources[0], step):  # lazily: a video is never held whole
            answer = stream.push(frame, seconds, name=name, top=top)
            if answer is None:  # skipped with a warning
                continue
            answers.append({"t": round(seconds, 3), **answer.to_dict()})
            belief = answer.floor_belief
            table.add_row(
                name,
                f"{seconds:.1f}",
                str(answer.floor) if answer.building is None else f"{answer.building}/{answer.floor}",
                f"{belief:.2f}",
                f"{answer.confidence:.2f}",
                ", ".join(answer.query_texts) or "-",
                ", ".join(s["frame"] for s in answer.support) or "-",
                answer.candidates[0].key if answer.candidates else "-",
            )
    except (ValueError, FileNotFoundError) as error:
        _fail(error)
    if as_json:
        print(json.dumps(answers, indent=2))
    else:
        console.print(table)


def _localize_bag(localizer, bag: Path, topics, out, ground_truth, options: dict, as_json: bool) -> None:
    """One fused answer per image of a bag; the answers bag and, with ground truth, the run's scores."""
    from textinplace.evaluation.recording import localize_recording
    from textinplace.recordings.bags import read_bag

    image_topic, pose_topic, tf, max_gap = topics
    if not image_topic:
        _fail(ValueError(f"{bag} is a bag: say which images to localise with --image-topic"))
    frames = read_bag(bag, image_topic, pose_topic, tf, max_gap)
    result = _run(localize_recording, localizer, frames, out, ground_truth, **options)
    if as_json:
        print(json.dumps(result, indent=2))
        return
    table = Table(title=f"{bag} {image_topic}: one answer per frame, fused over the stream")
    for column in ("t (s)", "floor", "confidence", "x", "y", "texts", "top image") + (
        ("true floor", "error (m)") if ground_truth else ()
    ):
        table.add_column(column)
    for a in result["answers"]:
        row = [f"{a['t']:.2f}", str(a["floor"]), f"{a['confidence']:.2f}", f"{a['x']:.1f}", f"{a['y']:.1f}"]
        row += [", ".join(a["texts"]) or "-", a["top"] or "-"]
        if ground_truth:
            row += [str(a["truth"]["floor"]), "-" if a["error_m"] is None else f"{a['error_m']:.1f}"]
        table.add_row(*row)
    console.print(table)
    if out is not None:
        console.print(f"wrote {result['messages']} answers to {out} (/textinplace/pose, /textinplace/floor)")
    if ground_truth:
        error, skipped = result["position_error_m"], result["selection"]["dropped"]["without_pose"]
        console.print(
            f"R@1 {result['recall_at_1']:.1f} % over {result['answered']} frames, floor right "
            f"{result['floor_accuracy']:.1f} %, position error median {error['median']} m, mean {error['mean']} m; "
            f"{skipped} frames without a ground-truth pose skipped",
            highlight=False,
        )


def print_results(result: dict) -> None:
    """Table II (recall per floor, VPR alone and re-ranked) and Table V (latency per stage)."""
    from textinplace.evaluation.recall import METHODS

    names = list(next(iter(result["results"].values()))["vpr"])
    table = Table(title=f"{result['dataset']}: {result['num_queries']} queries, {result['num_database']} database")
    table.add_column("floor")
    table.add_column("queries", justify="right")
    methods = [m for m in METHODS if m in next(iter(result["results"].values()))]
    for method in methods:
        for name in names:
            table.add_column(f"{METHODS[method]} {name}", justify="right")
    for group, values in result["results"].items():
        row = [group, str(values["num_queries"])]
        row += [f"{values[m][n]:.1f}" for m in methods for n in names]
        table.add_row(*row)
    console.print(table)
    for method, calibration in result.get("calibration", {}).items():
        best = calibration["at_95_precision"]
        console.print(
            (
                f"{METHODS[method]}: at 95 % precision {best['answered']} of {result['num_queries']} queries "
                f"answered (confidence >= {best['threshold']})"
                if best
                else f"{METHODS[method]}: no confidence threshold reaches 95 % precision"
            )
            + (
                f"; confidence AUC {calibration['auc']} (0.5: it tells right answers from wrong no better than chance)"
                if calibration.get("auc") is not None
                else ""
            )
        )
    latency = result["latency_ms"]
    console.print(
        "latency per query (ms): "
        + ", ".join(f"{k} {v:.1f}" for k, v in latency.items())
        + f"; sum {sum(latency.values()):.1f} (a live query runs its text and VPR branches side by side)"
    )


@app.command("eval")
def evaluate_command(
    dataset_dir: Path,
    backbone: Backbone = DEFAULTS.backbone,
    aggregator: Aggregator = DEFAULTS.aggregator,
    checkpoint: Checkpoint = None,
    det_side: DetSide = DEFAULTS.det_side,
    vpr_side: VprSide = DEFAULTS.vpr_side,
    det_runtime: DetRuntime = DEFAULTS.det_runtime,
    k: TopK = RERANK.top_k,
    filters: Filters = DEFAULT_FILTERS,
    score: ScoreOpt = RERANK.score,
    fix_confusions: Confusions = RERANK.fix_confusions,
    threshold: Annotated[float, typer.Option(help="positive: same floor and within this many metres")] = 10.0,
    recall: Annotated[str, typer.Option(help="comma-separated K of Recall@K")] = "1,5,10",
    exclude: Annotated[Path | None, typer.Option(help="CSV of (query, database) names to ignore")] = None,
    cache: Annotated[Path | None, typer.Option(help="where the maps of both sides are kept")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results as JSON")] = None,
    report: Annotated[Path | None, typer.Option(help="write an HTML report with figures")] = None,
    stream: Annotated[
        bool, typer.Option("--stream", help="also answer each query after its stream (DATASET_DIR/streams.csv)")
    ] = False,
    stream_heights: Annotated[
        bool,
        typer.Option(
            help="--stream: each frame gives the robot's height, as odometry would (its floor x 3.5 m + noise)"
        ),
    ] = False,
    index_kind: IndexKind = None,
    code_bytes: CodeBytes = INDEX.code_bytes,
) -> None:
    """Recall@K per floor, VPR alone and re-ranked, and latency per stage, on DATASET_DIR/{database,queries}.

    With --stream, each query is also answered after the frames before it (streams.csv: query, frames,
    seconds); none of a query's stream frames can answer it. With --stream-heights a ride of n storeys
    between two frames moves the floor belief n floors (StreamConfig.floor_height_m), as for a robot that
    knows its height."""
    from textinplace.evaluation.run import evaluate

    config = Config(
        _model(backbone, aggregator, checkpoint, det_side, vpr_side, det_runtime),
        _rerank(k, filters, score, fix_confusions),
        index=_index(index_kind, code_bytes) or IndexConfig(),
    )
    ks = _run(lambda: [int(v) for v in recall.split(",") if v.strip()])
    result = _run(
        evaluate, dataset_dir, config, threshold, ks, exclude, cache, stream=stream, stream_heights=stream_heights
    )
    print_results(result)
    if json_path:
        json_path.write_text(json.dumps(result, indent=1))
        console.print(f"wrote {json_path}")
    if report:
        from textinplace.evaluation.report import write_report

        write_report(result, report)
        console.print(f"wrote {report}")


@import_app.command("ie-tower")
def import_ie_tower_command(
    src: Path,
    out: Path,
    window: Annotated[int, typer.Option(help="each query ignores its own video's frames within +-N")] = 5,
    stream_length: StreamLength = "4",
    copy: Annotated[bool, typer.Option(help="copy the images instead of linking them")] = False,
) -> None:
    """IE Tower (dataset.csv + processed_frames/) -> the evaluation layout, floors from labels, and streams.csv."""
    from textinplace.datasets.importers import import_ie_tower

    length = _stream_length(stream_length)
    counts = _run(import_ie_tower, src, out, window=window, link=not copy, stream_length=length)
    console.print(
        f"{out}: {counts['queries']} queries, {counts['database']} database images, "
        f"{counts['excluded_pairs']} excluded pairs in exclude_window{window}.csv, "
        f"{counts['stream_frames']} stream frames in streams.csv"
    )


@import_app.command("vpr-bench")
def import_vpr_bench_command(
    src: Path,
    out: Path,
    window: Annotated[int, typer.Option(help="frames within +-N are positives")] = 2,
    stream_length: StreamLength = "4",
    copy: Annotated[bool, typer.Option(help="copy the images instead of linking them")] = False,
) -> None:
    """A VPR-Bench folder (query/, ref/, ground_truth_new.npy) -> the evaluation layout, pseudo-coordinates."""
    from textinplace.datasets.importers import import_vpr_bench

    length = _stream_length(stream_length)
    counts = _run(import_vpr_bench, src, out, positives_window=window, link=not copy, stream_length=length)
    console.print(
        f"{out}: {counts['queries']} queries, {counts['database']} database images; "
        f"ground truth reproduced for {counts['queries_matching_gt']} queries"
    )


EveryM = Annotated[float, typer.Option(help="keep a frame every N metres moved (0 and --every-deg 0: every frame)")]
EveryDeg = Annotated[float, typer.Option(help="... or every N degrees turned")]
Blur = Annotated[float, typer.Option(help="drop frames whose variance of the Laplacian is below this (0: keep)")]
CameraYaw = Annotated[float, typer.Option(help="degrees added to every heading (a camera looking left: 90)")]
FloorOpt = Annotated[int | None, typer.Option("--floor", help="the whole run is on this floor")]
FloorHeight = Annotated[float | None, typer.Option(help="floor = round((z - z0) / H), z0 the first pose's height")]
FloorsCsv = Annotated[Path | None, typer.Option("--floors", help="CSV of time ranges: start,end,floor (seconds)")]
MaxGap = Annotated[float, typer.Option(help="seconds: an image with no pose this near is skipped")]
Up = Annotated[str, typer.Option(help="the world's up axis: z, y or -y")]
Scale = Annotated[float, typer.Option(help="metres per unit of the model")]
Step = Annotated[float, typer.Option(help="seconds between frames (the file has no time)")]


def _floors(floor: int | None, floor_height: float | None, floors: Path | None, floor_zero: float | None = None):
    from textinplace.recordings.selection import FloorRule, read_floor_ranges

    return FloorRule(floor, floor_height, read_floor_ranges(floors) if floors else (), floor_zero)


def _recording_options():
    """The options every ``import <recording>`` command takes after its reader's own: (name, annotation, default)."""
    from textinplace.recordings.selection import SelectionConfig

    defaults = SelectionConfig()
    return [
        ("side", Annotated[str, typer.Option(help="database (a mapping run) or queries (+ streams.csv)")], "database"),
        ("every_m", EveryM, defaults.every_m),
        ("every_deg", EveryDeg, defaults.every_deg),
        ("blur", Blur, defaults.blur_threshold),
        ("camera_yaw", CameraYaw, 0.0),
        ("floor", FloorOpt, None),
        ("floor_height", FloorHeight, None),
        ("floors", FloorsCsv, None),
        ("floor_zero", Annotated[float | None, typer.Option(help="--floor-height: z of floor 0 (default: z0)")], None),
        ("stream_length", Annotated[int, typer.Option(help="queries: frames before each query in streams.csv")], 4),
    ]


def _is_option(annotation) -> bool:
    return any(isinstance(m, typer.models.OptionInfo) for m in getattr(annotation, "__metadata__", ()))


def recording_import(name: str):
    """Register ``import NAME``: the decorated reader's arguments (it returns frames) plus the selection's
    options, then :func:`~textinplace.recordings.runs.write_run` into OUT."""
    import functools
    import inspect

    def register(read):
        shared = _recording_options()
        own = list(inspect.signature(read, eval_str=True).parameters.values())
        target = Annotated[
            Path, typer.Argument(help="where the run goes: OUT/database or OUT/queries, OUT/import.json")
        ]
        out = inspect.Parameter("out", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=target)
        extra = [inspect.Parameter(n, inspect.Parameter.KEYWORD_ONLY, default=d, annotation=a) for n, a, d in shared]
        positional = [p for p in own if p.default is inspect.Parameter.empty and not _is_option(p.annotation)]
        options = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own if p not in positional]
        parameters = positional + [out] + options + extra

        @functools.wraps(read)
        def command(**kwargs) -> None:
            from textinplace.recordings.runs import write_run
            from textinplace.recordings.selection import SelectionConfig

            run = {n: kwargs.pop(n) for n, _, _ in shared}
            target = kwargs.pop("out")
            selection = _run(SelectionConfig, run["every_m"], run["every_deg"], run["blur"], run["camera_yaw"])
            floors = _run(_floors, run["floor"], run["floor_height"], run["floors"], run["floor_zero"])
            source = " ".join(str(kwargs[p.name]) for p in positional)
            frames = read(**kwargs)
            report = _run(write_run, frames, target, source, run["side"], selection, floors, run["stream_length"])
            console.print(f"{target}: {report['summary']}", highlight=False)

        command.__signature__ = inspect.Signature(parameters)
        command.__annotations__ = {p.name: p.annotation for p in parameters} | {"return": None}
        import_app.command(name)(command)
        return read

    return register


@recording_import("rosbag")
def import_rosbag_command(
    bag: Annotated[Path, typer.Argument(help="a ROS 1 .bag, a ROS 2 bag folder, or a .db3/.mcap file")],
    image_topic: Annotated[str, typer.Option(help="sensor_msgs/Image or CompressedImage topic")],
    pose_topic: Annotated[str | None, typer.Option(help="nav_msgs/Odometry or geometry_msgs/Pose*Stamped")] = None,
    tf: Annotated[tuple[str, str] | None, typer.Option(help="PARENT CHILD: the camera's pose from /tf")] = None,
    max_gap: MaxGap = 0.1,
):
    """A robot's ROS bag -> OUT/database (or queries) in the layout: keyframes, poses, floors."""
    from textinplace.recordings.bags import read_bag

    if not (pose_topic or tf):
        _fail(ValueError("give --pose-topic or --tf PARENT CHILD: a map needs each image's pose"))
    return read_bag(bag, image_topic, pose_topic, tf, max_gap)


@recording_import("tum")
def import_tum_command(
    trajectory: Annotated[Path, typer.Argument(help="timestamp tx ty tz qx qy qz qw per line")],
    images: Annotated[Path, typer.Argument(help="a folder of <timestamp>.png/.jpg, or a video")],
    max_gap: MaxGap = 0.1,
    video_start: Annotated[float | None, typer.Option(help="a video's first frame in the trajectory's clock")] = None,
    up: Up = "z",
):
    """A TUM trajectory with its images or video -> the layout."""
    from textinplace.recordings.files import read_tum

    return read_tum(trajectory, images, max_gap, video_start, up)


@recording_import("colmap")
def import_colmap_command(
    images_txt: Annotated[Path, typer.Argument(help="a COLMAP text model's images.txt")],
    image_dir: Annotated[Path, typer.Argument(help="the folder its image names are relative to")],
    step: Step = 1.0,
    up: Up = "-y",
    scale: Scale = 1.0,
):
    """A COLMAP model (world-to-camera, wxyz) -> the layout."""
    from textinplace.recordings.files import read_colmap

    return read_colmap(images_txt, image_dir, step, up, scale)


@recording_import("nerfstudio")
def import_nerfstudio_command(
    transforms: Annotated[Path, typer.Argument(help="nerfstudio's transforms.json")],
    step: Step = 1.0,
    up: Up = "z",
    scale: Scale = 1.0,
):
    """A nerfstudio capture (camera-to-world, OpenGL axes) -> the layout."""
    from textinplace.recordings.files import read_nerfstudio

    return read_nerfstudio(transforms, step, up, scale)


@recording_import("stray")
def import_stray_command(folder: Annotated[Path, typer.Argument(help="holds rgb.mp4 and odometry.csv")]):
    """A Stray Scanner export (ARKit poses) -> the layout."""
    from textinplace.recordings.files import read_stray

    return read_stray(folder)


@recording_import("record3d")
def import_record3d_command(folder: Annotated[Path, typer.Argument(help="holds metadata.json and rgbd/")]):
    """A Record3D export (ARKit poses) -> the layout."""
    from textinplace.recordings.files import read_record3d

    return read_record3d(folder)


@app.command("spot-eval")
def spot_eval_command(
    root: Path,
    det_side: DetSide = DEFAULTS.det_side,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the metrics as JSON")] = None,
) -> None:
    """Text-spotting precision/recall/h-mean on an ICDAR 2015-style folder (images/ + gts/)."""
    from textinplace.evaluation.spot_eval import evaluate_spotter

    result = _run(evaluate_spotter, root, ModelConfig(det_side=det_side))
    table = Table(title=f"{root}: {result['num_images']} images, detector side {det_side} px")
    for column in ("", "precision", "recall", "h-mean"):
        table.add_column(column)
    for prefix, name in (("det", "detection"), ("e2e", "end-to-end")):
        table.add_row(name, *(f"{100 * result[f'{prefix}_{m}']:.1f}" for m in ("precision", "recall", "hmean")))
    console.print(table)
    console.print(f"{result['ms_per_image']:.0f} ms per image")
    if json_path:
        json_path.write_text(json.dumps(result, indent=1))


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="where the building, maps and report go")] = Path("runs/demo"),
    preset: Annotated[str, typer.Option(help="tiny, demo or full")] = "demo",
    seed: int = 0,
    backbone: Backbone = DEFAULTS.backbone,
    filters: Filters = DEFAULT_FILTERS,
    score: ScoreOpt = RERANK.score,
) -> None:
    """Render a synthetic building (once), map and evaluate it, and write OUT/report.html."""
    from textinplace.demo import run_demo

    config = Config(ModelConfig(backbone=backbone), RerankConfig(filters=_filters(filters), score=score))
    result = _run(run_demo, out, preset, seed, config)
    print_results(result)
    console.print(f"wrote {out / 'results.json'} and {out / 'report.html'}")


@app.command()
def synth(
    out: Path,
    preset: Annotated[str, typer.Option(help="tiny, demo or full")] = "demo",
    seed: Annotated[int, typer.Option(help="layout and runs are deterministic for a seed")] = 0,
    trajectories: Annotated[
        bool, typer.Option(help="walk the query run: stream/ frames, streams.csv, some walks change floors")
    ] = False,
    frame_spacing: Annotated[
        float | None,
        typer.Option(help="with --trajectories: metres between walk frames (default 0.75; walks keep their length)"),
    ] = None,
) -> None:
    """Render a synthetic multi-floor building with scene text into OUT (the evaluation layout)."""
    from textinplace.demo import ensure_building

    _run(ensure_building, out, preset, seed, trajectories, frame_spacing)


@app.command("synth-train")
def synth_train(
    out: Path,
    buildings: Annotated[int, typer.Option(min=1, help="buildings 0 .. N-1; finished ones are skipped")] = 8,
    preset: Annotated[str, typer.Option(help="the preset each building varies: tiny, demo or full")] = "demo",
) -> None:
    """Render a training set: N synthetic buildings (database run only) into OUT/b0000, OUT/b0001, ...,
    each varied deterministically from its index; `textinplace train OUT --source poses` trains on it."""
    from textinplace.synth.trainset import render_training_set

    manifest = _run(render_training_set, out, buildings, preset)
    console.print(f"{len(manifest['buildings'])} buildings, {manifest['images']} images in {out}")


@app.command()
def train(
    data: Annotated[str, typer.Argument(help="GSV-Cities root, an evaluation-layout folder, or a CSV")],
    out: Annotated[Path, typer.Option(help="checkpoints, logs and the feature cache go here")],
    source: Annotated[
        str, typer.Option(help="gsv, poses (CosPlace-style classes) or videos (frame windows)")
    ] = "poses",
    backbone: Backbone = DEFAULTS.backbone,
    aggregator: Aggregator = "boq",
    head: Annotated[str, typer.Option(help="native, boq, linear or conv")] = "native",
    head_dim: Annotated[int | None, typer.Option(help="non-native heads: projection width (default: M1's)")] = None,
    boq_queries: Annotated[int, typer.Option(help="head boq: learned queries per block")] = 16,
    boq_layers: Annotated[int, typer.Option(help="head boq: blocks")] = 1,
    boq_rows: Annotated[int, typer.Option(help="head boq: output rows (descriptor = head-dim x rows)")] = 4,
    labels: Annotated[str, typer.Option(help="videos: comma-separated labels to train on")] = "",
    floors: Annotated[str, typer.Option(help="poses: comma-separated floors to train on")] = "",
    cell_m: Annotated[float, typer.Option(help="poses: class cell size in metres")] = 2.0,
    heading_deg: Annotated[float, typer.Option(help="poses: heading bin in degrees")] = 30.0,
    window: Annotated[int, typer.Option(help="videos: consecutive frames per class")] = 5,
    min_images: Annotated[int, typer.Option(help="classes with fewer images are dropped")] = 4,
    val_dir: Annotated[Path | None, typer.Option(help="an evaluation-layout folder never used for testing")] = None,
    val_exclude: Annotated[Path | None, typer.Option(help="exclusion CSV for the validation folder")] = None,
    places: Annotated[int, typer.Option(help="places per batch (P); 4 images each")] = 64,
    augmentations: Annotated[int, typer.Option(help="augmented copies of each image in the feature cache")] = 2,
    epochs: int = 10,
    patience: int = 3,
    lr: float = 1e-4,
    seed: int = 0,
    device: Annotated[str, typer.Option(help="auto, cpu or cuda")] = "auto",
) -> None:
    """Train the VPR branch (multi-similarity loss) on cached features of the frozen M1."""
    from textinplace.training import TrainConfig
    from textinplace.training import train as run_training

    config = TrainConfig(
        source=source,
        data=data,
        out_dir=str(out),
        model=ModelConfig(backbone=backbone, aggregator=aggregator),
        head=head,
        head_dim=head_dim,
        boq_queries=boq_queries,
        boq_layers=boq_layers,
        boq_rows=boq_rows,
        labels=tuple(v for v in labels.split(",") if v),
        floors=tuple(int(v) for v in floors.split(",") if v),
        cell_m=cell_m,
        heading_deg=heading_deg,
        window=window,
        min_images=min_images,
        val_dir=str(val_dir) if val_dir else None,
        val_exclude=str(val_exclude) if val_exclude else None,
        places_per_batch=places,
        augmentations=augmentations,
        epochs=epochs,
        patience=patience,
        lr=lr,
        seed=seed,
        device=device,
    )
    best = _run(run_training, config)
    console.print(f"best checkpoint: {best} (use --checkpoint {best})")


@app.command("train-text")
def train_text(
    words: Annotated[Path, typer.Argument(help="word crops with gt.txt (e.g. ICDAR 2015 word-train)")],
    out: Annotated[Path, typer.Option(help="weights text_adapter.pt / text_bridge.pt, caches, report.json")],
    scenes: Annotated[list[Path] | None, typer.Option(help="synthetic buildings (views + gts/) for the bridge")] = None,
    mode: Annotated[str, typer.Option(help="adapter, bridge or both")] = "both",
    epochs: int = 8,
    held_share: Annotated[float, typer.Option(help="share of the word crops held apart for the accuracy")] = 0.12,
    det_side: DetSide = DEFAULTS.det_side,
    pairs: Annotated[int, typer.Option(help="two-word lines made from the training crops (teach the space)")] = 2000,
) -> None:
    """Train the text branch's adapter and bridge (detector and recogniser frozen, CTC loss)."""
    import logging

    from textinplace.training.text_branch import fit_text_branches

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    modes = {"adapter": ("adapter",), "bridge": ("adapter", "bridge"), "both": ("adapter", "bridge")}.get(mode)
    if modes is None:
        _fail(ValueError(f"--mode {mode!r}: expected adapter, bridge or both"))
    options = {"held_share": held_share, "epochs": epochs, "det_side": det_side, "pairs": pairs}
    report = _run(fit_text_branches, words, out, scenes or (), modes, **options)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    console.print(json.dumps(report["held_apart"], indent=1))
    console.print(f"weights: {report['weights']} (ModelConfig text_branch=MODE, text_weights=FILE)")


@app.command()
def panorama(
    images: list[Path],
    out: Annotated[Path, typer.Option(help="folder for the perspective views")],
    fov: Annotated[float, typer.Option(help="horizontal field of view (degrees)")] = 90.0,
    width: int = 640,
    height: int = 480,
) -> None:
    """Cut equirectangular panoramas into four perspective views (headings 0, 90, 180, 270)."""
    from textinplace.synth.panorama import cut_panorama_files

    written = _run(cut_panorama_files, images, out, fov_deg=fov, size=(width, height))
    console.print(f"wrote {len(written)} views to {out}")


SERVICE = ServiceConfig()


@app.command()
def serve(
    maps: Annotated[list[Path], typer.Argument(help="maps (or one folder of maps) to serve, one per building")],
    host: Annotated[str, typer.Option(help="address to listen on; any but loopback needs a token")] = SERVICE.host,
    port: int = SERVICE.port,
    token_file: Annotated[
        Path | None, typer.Option(help="file holding the bearer token (else TEXTINPLACE_TOKEN; none: no token)")
    ] = None,
    workers: Annotated[int, typer.Option(min=1, help="requests extracted at once")] = SERVICE.workers,
    queue: Annotated[int, typer.Option(min=0, help="requests that may wait; beyond, 503")] = SERVICE.queue,
    max_upload_mb: Annotated[float, typer.Option(min=0.001, help="largest upload (413)")] = SERVICE.max_upload_mb,
    floor_height: Annotated[float, typer.Option(help="metres per floor (the pose's z)")] = SERVICE.floor_height_m,
    read_policy: ReadPolicy = STREAM.read_policy,
    read_interval: ReadInterval = STREAM.read_interval_s,
    read_carry: ReadCarry = STREAM.read_carry,
    read_ahead: ReadAhead = STREAM.read_ahead,
    read_line_width: ReadLineWidth = STREAM.read_line_width,
) -> None:
    """Serve MAPS over HTTP: POST /v1/localize, POST and DELETE /v1/images, GET /v1/map, /metrics, a page at /;
    with several maps, GET /v1/maps and /v1/maps/{name}/... (the plain routes use the first)."""
    from textinplace.service.auth import check_binding, read_token

    token = _run(read_token, token_file)
    config = ServiceConfig(
        host=host,
        port=port,
        workers=workers,
        queue=queue,
        max_upload_mb=max_upload_mb,
        stream=replace(
            _run(_stream, read_policy, read_interval, read_carry, read_ahead, read_line_width),
            floor_height_m=floor_height,
        ),
    )
    _run(check_binding, config.host, token)  # before the networks are imported

    from textinplace.service.app import serve as serve_map

    _run(serve_map, maps, config, token)
