"""Stream cost (issue 26): the CPU a stream spends per frame by read policy, beside its answers.

    python benchmarks/stream_cost.py [--synthetic runs/synth/demo-traj [runs/synth/demo-traj-dense]]
        [--coarse 480,320] [--line-widths 128] [--whole-walks] [--no-ie-tower] [--runtimes onnxruntime,openvino]
        [--policies REGEX]

Every frame the IE Tower dev 4-frame streams use (and, with --synthetic, a rendered building's walks)
is extracted once per way of reading it, on one thread, with the process CPU time of each stage: the
VPR branch alone (``Extractor(read=False)``), the full read (``Extractor.read``) and the coarse to fine
read from a pass at each --coarse side (``StreamConfig.read_coarse_side``), each also with its short
lines read from each of --line-widths (``StreamConfig.read_line_width``) where a row does, and the full read with the
detector on OpenVINO (``ModelConfig.det_runtime``), and the recogniser too (``rec_runtime``), whose policies read
the map with them too; each frame by every runtime in turn, so that a drift of the machine's speed
falls on all alike (round 17; before, all frames by one runtime, then by the next; since round 19 the runtime
that goes first changes from frame to frame). Stages are cached per frame
under WORK/stream_cost/ so a run resumes. Each policy (when a frame is read, and how) then answers every
query through ``evaluate(stream=True)`` with leave-out evidence, in the split and the +-5 window
protocol, from the same cached maps as benchmarks/streams.py (the map itself is always read in full);
the IE Tower tune floors' walks too (their frames are dev's), where the ``map`` gate's settings were
chosen; with --whole-walks also every query's walk so far (a robot's stream: IE Tower's 17 frames on
average), where a stream's first frame (read in full but with ``read_coarse_first``) weighs less.
A frame read with carried lines (``StreamConfig.read_carry``: a plate seen in the last read frame is
taken over, not read again) depends on the frames read before it in its stream, so a carrying policy
reads each stream in order, the frames it reads (a gate's choice: those of the same policy without
carried lines, evaluated first; its choice does not depend on what is read, and the run checks that the
carrying policy read the same frames) each as the policy reads it (cached per query, per protocol's
frames read, per runtime). Per policy: stream R@1, the
share of frames read, the frames whose full read keeps a digit text that the policy skipped or read
without one, and the CPU per frame: the VPR branch plus the read it ran (and the fusion; a read started
ahead that the frame's own gate does not want is cancelled once its retrieval decides, so it costs its
CPU up to the VPR branch's, beside which it ran, since round 14; its whole read before), mean and p95
over the streams' frames, against reading every frame in full (round 9's default, the first row). A
single query (no stream) is read in full by every policy: its cost does not change. --no-ie-tower leaves
the IE Tower sets out; --runtimes and --policies (a regular expression over the rows' labels) keep only
some rows, and only what those rows read is measured.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import time
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
from common import WORK, arguments, command, markdown_table, taking_turns, write
from streams import IE_SETS, WINDOW, ie_tower_sets, walk_set

from textinplace.api import Extraction, Extractor, normalised_texts
from textinplace.atomic import write_atomically
from textinplace.config import Config, ModelConfig, RerankConfig, StreamConfig
from textinplace.datasets.layout import read_streams
from textinplace.evaluation.run import evaluate
from textinplace.images import image_size, load_image
from textinplace.stream import read_carrying
from textinplace.text.filters import digit_filter
from textinplace.text.recognizer import MIN_WIDTH
from textinplace.text.spotter import TextBox

FULL = 0  # the read side meaning "in full"
CARRY = "carried lines"  # a stream's lines of its last read frame carried (read per stream, in order)
OPENVINO = "OpenVINO detector"  # the detector on OpenVINO at its own precision (bfloat16 on AMX / AVX-512 BF16)
OPENVINO_REC = "OpenVINO detector and recogniser"
RUNTIME_MODELS = {  # what a policy's ``runtime`` names: the networks a frame (and the map) is read with
    "onnxruntime": replace(ModelConfig(), det_runtime="onnxruntime", rec_runtime="onnxruntime"),
    "openvino": replace(ModelConfig(), det_runtime="openvino", rec_runtime="onnxruntime"),
    "openvino+rec": replace(ModelConfig(), det_runtime="openvino", rec_runtime="openvino"),
}


class Policy(NamedTuple):
    """When and how a stream reads a frame (``stream``: its read policy, and its coarse side for the frames
    ``StreamConfig.coarse_side_for`` sends to one) and with which detector and recogniser runtimes (a key
    of :data:`RUNTIME_MODELS`: the map is then read with them too)."""

    stream: StreamConfig
    runtime: str = "onnxruntime"

    def stage(self, size: tuple[int, int], position: int) -> str:
        """The read a frame of ``size`` (width, height) at ``position`` in its stream gets, as a stage key
        (:func:`stage_key`): the side it is read from (:data:`FULL`: in full, as a stream's first frame is
        unless ``read_coarse_first``) and its lines' width (``StreamConfig.read_line_width``)."""
        detector_side = RUNTIME_MODELS[self.runtime].det_side
        side = self.stream.coarse_side_for(size, detector_side, first=position == 0) or FULL
        return stage_key(side, self.stream.read_line_width)


def stage_key(side: int, line_width: int = MIN_WIDTH) -> str:
    """A read's key in the stage cache: ``"SIDE"`` (0: in full), or ``"SIDE lines WIDTH"`` for lines read
    from a narrower width than rapidocr's 320 (caches made before round 20 keep their keys)."""
    return str(side) if line_width == MIN_WIDTH else f"{side} lines {line_width}"


def stage_read(key: str) -> tuple[int, int]:
    """(coarse side, line width) of a :func:`stage_key`."""
    side, _, width = key.partition(" lines ")
    return int(side), int(width or MIN_WIDTH)


def stage_label(key: str) -> str:
    """``read in full`` / ``read coarse N``, with ``, lines from W`` where narrower than 320."""
    side, width = stage_read(key)
    label = "read in full" if side == FULL else f"read coarse {side}"
    return label if width == MIN_WIDTH else f"{label}, lines from {width}"


def policies(coarse_sides: list[int], line_widths: list[int] = ()) -> dict[str, Policy]:
    """Label -> policy: reading every frame in full (round 9's default) first, the ``map`` gate (round 10's
    default) next, then the gate's settings around it and the other policies, each with the detector on
    onnxruntime; last reading every frame and the gate (the default) with the detector on OpenVINO, and
    the gate reading the frames the detector enlarges coarse to fine at each coarse side (after a stream's
    first frame, round 17's default, and from its first), and from its first with each of ``line_widths``
    (``StreamConfig.read_line_width``, round 20)."""
    # round 9's reading: in full, lines padded to 320 (coarse rows: after the first frame)
    base = replace(StreamConfig(), read_coarse_side=0, read_coarse_first=False, read_line_width=MIN_WIDTH)
    always = replace(base, read_policy="always")
    out = {"always, in full (round 9)": Policy(always, runtime="onnxruntime")}
    out[f"map gate (top {base.read_neighbours}, every {base.read_every}; round 10's default)"] = Policy(base)
    for neighbours, every in ((1, 8), (2, 8), (3, 8), (5, 4), (10, 8)):
        gate = replace(base, read_policy="map", read_neighbours=neighbours, read_every=every)
        out[f"map gate (top {neighbours}, every {every})"] = Policy(gate)
    everywhere = replace(always, read_coarse_frames="all")
    for side in coarse_sides:
        out[f"always, coarse {side} after the first"] = Policy(replace(everywhere, read_coarse_side=side))
    out[f"always, {CARRY}"] = Policy(replace(always, read_carry=True))
    for interval in (0.7, 1.0):
        out[f"map gate, one read per {interval} s"] = Policy(replace(base, read_interval_s=interval))
    out["always, one read per 0.7 s"] = Policy(replace(always, read_interval_s=0.7))
    out["belief (read_every 4), in full"] = Policy(replace(base, read_policy="belief", read_every=4))
    out["every 2nd frame, in full"] = Policy(replace(base, read_policy="every", read_every=2))
    for side in coarse_sides[:1]:
        belief = replace(base, read_policy="belief", read_every=4, read_coarse_side=side, read_coarse_frames="all")
        out[f"belief, coarse {side}"] = Policy(belief)
        out[f"map gate, coarse {side}"] = Policy(replace(base, read_coarse_side=side, read_coarse_frames="all"))
    out[f"always, {OPENVINO}"] = Policy(always, runtime="openvino")
    out[f"map gate, {OPENVINO}"] = Policy(base, runtime="openvino")
    out[f"map gate, decided ahead, {OPENVINO}"] = Policy(replace(base, read_ahead="decide"), runtime="openvino")
    out[f"map gate, started ahead, {OPENVINO}"] = Policy(replace(base, read_ahead="start"), runtime="openvino")
    out[f"map gate and belief, {OPENVINO}"] = Policy(replace(base, read_policy="map-belief"), runtime="openvino")
    belief = replace(base, read_policy="belief", read_every=4)
    out[f"belief (read_every 4), {OPENVINO}"] = Policy(belief, runtime="openvino")
    out[f"always, {OPENVINO_REC}"] = Policy(always, runtime="openvino+rec")
    out[f"map gate, {OPENVINO_REC}"] = Policy(base, runtime="openvino+rec")
    out[f"map gate, started ahead, {OPENVINO_REC}"] = Policy(replace(base, read_ahead="start"), runtime="openvino+rec")
    for side in coarse_sides:
        enlarged = replace(base, read_coarse_side=side, read_coarse_frames="upscaled")
        label = f"map gate, {OPENVINO}, coarse {side} where enlarged"
        out[f"{label} after the first frame"] = Policy(enlarged, runtime="openvino")  # round 17's default
        out[label] = Policy(replace(enlarged, read_coarse_first=True), runtime="openvino")
        for width in line_widths:
            narrow = replace(enlarged, read_coarse_first=True, read_line_width=width)
            out[f"{label}, lines from {width}"] = Policy(narrow, runtime="openvino")
        carrying = replace(enlarged, read_coarse_first=True, read_carry=True)
        out[f"{label}, {CARRY}"] = Policy(carrying, runtime="openvino")  # round 21
    default = StreamConfig(), ModelConfig()
    return {
        label + (" (the default)" if (p.stream, RUNTIME_MODELS[p.runtime]) == default else ""): p
        for label, p in out.items()
    }


def stream_frames(dataset: Path, queries: list[str]) -> dict[str, Path]:
    """Key -> image file of every frame the streams of ``queries`` use, and of the queries."""
    streams = read_streams(dataset)
    frames = {q: dataset / "queries" / q for q in queries}
    for q in queries:
        if q in streams:
            frames |= {key: dataset / side / key for side, key in streams[q].frames}
    return frames


def cpu(call, *args, **kwargs):
    """(result, CPU seconds of this process) of ``call(*args, **kwargs)``."""
    start = time.process_time()
    result = call(*args, **kwargs)
    return result, time.process_time() - start


def measure_runtimes(frames: dict[str, Path], labelled: dict[str, Policy], cache: Path, extractors: dict) -> dict:
    """Runtime (:data:`RUNTIME_MODELS`) -> key -> {"vpr": CPU s, "read": {stage: [CPU s, texts]}, "size":
    [width, height]} for every frame, read in full by onnxruntime (what every row is compared with) and as
    each policy of a runtime reads it as a stream's first frame and after it (:meth:`Policy.stage`: coarse
    only for a frame the detector enlarges, with ``upscaled``; its lines from ``read_line_width``).

    Each frame is measured by every runtime in turn, so that a drift of the machine's speed during the run
    falls on all of them alike, the runtime that goes first changing from frame to frame (since round 19:
    the one measured first on a frame took some 5 ms more for the same VPR branch, EfficientNet-Lite0 in
    onnxruntime under every runtime). Resumed from ``cache`` (onnxruntime's) and its ``-RUNTIME`` siblings.
    """
    files, stages = {}, {}
    for runtime in extractors:
        files[runtime] = cache if runtime == "onnxruntime" else cache.with_name(f"{cache.stem}-{runtime}.json")
        stages[runtime] = json.loads(files[runtime].read_text()) if files[runtime].is_file() else {}
        for key, entry in stages[runtime].items():
            if key in frames and "size" not in entry:  # a cache from before round 17
                entry["size"] = list(image_size(frames[key]))

    def reads(runtime: str, size: list[int]) -> list[str]:  # in full by onnxruntime: what every row is compared with
        wanted = {p.stage(size, position) for p in labelled.values() if p.runtime == runtime for position in (0, 1)}
        return sorted(wanted | ({stage_key(FULL)} if runtime == "onnxruntime" else set()))

    def missing(runtime: str, key: str) -> bool:
        entry = stages[runtime].get(key)
        return entry is None or any(read not in entry["read"] for read in reads(runtime, entry["size"]))

    todo = [key for key in frames if any(missing(runtime, key) for runtime in extractors)]
    for done, key in enumerate(todo, start=1):
        image = load_image(frames[key])
        for runtime in taking_turns(list(extractors), done):
            if not missing(runtime, key):
                continue
            extractor = extractors[runtime]
            extraction, vpr_s = cpu(extractor, image, read=False)
            size = [image.shape[1], image.shape[0]]
            entry = stages[runtime].setdefault(key, {"vpr": vpr_s, "read": {}, "size": size})
            for stage in reads(runtime, entry["size"]):
                side, width = stage_read(stage)
                read, read_s = cpu(extractor.read, image, extraction, side, line_width=width)
                entry["read"][stage] = [read_s, [t.to_dict() for t in read.texts]]
        if done % 50 == 0 or done == len(todo):
            for runtime in extractors:
                files[runtime].write_text(json.dumps(stages[runtime]))
            print(f"{cache.name}: {done}/{len(todo)} frames measured", flush=True)
    return {runtime: {key: stages[runtime][key] for key in frames} for runtime in extractors}


def walk(streams: dict, query: str) -> list[tuple[str, str]]:
    """(side, key) of each frame of ``query``'s stream (:func:`read_streams`), then of the query itself."""
    return [*(streams[query].frames if query in streams else ()), ("queries", query)]


def measure_carried(
    dataset: Path, reads: dict[str, list[bool] | None], cache: Path, extractor: Extractor, policy: Policy, sizes: dict
) -> dict[str, list]:
    """Query -> [CPU s, texts] of each frame of its stream and the query as a stream with carried lines
    reads them (:func:`~textinplace.stream.read_carrying`): the frames ``reads[query]`` marks (None: every
    one; a frame left unread gets [0, []]), each as :meth:`Policy.stage` reads it at its place (``sizes``:
    key -> (width, height)), carrying the lines of the last frame read. Resumed from ``cache``, keyed by
    query and the reads."""
    done = json.loads(cache.read_text()) if cache.is_file() else {}
    streams = read_streams(dataset)
    frames = {q: walk(streams, q) for q in reads}
    planned = {  # query -> the stage each frame is read at (None: not read)
        q: [
            policy.stage(sizes[key], position) if reads[q] is None or reads[q][position] else None
            for position, (_, key) in enumerate(frames[q])
        ]
        for q in reads
    }
    names = {q: f"{q}|{','.join(stage or '-' for stage in plan)}" for q, plan in planned.items()}
    todo = [q for q in reads if names[q] not in done]
    for count, query in enumerate(todo, start=1):
        last_read, out = None, []
        for (side, key), stage in zip(frames[query], planned[query]):
            if stage is None:
                out.append([0.0, []])
                continue
            blank = Extraction(np.empty(0), [], {"sts": 0.0})
            coarse, width = stage_read(stage)
            image = load_image(dataset / side / key)
            (read, last_read), read_s = cpu(read_carrying, extractor, image, blank, coarse, last_read, width)
            out.append([read_s, [t.to_dict() for t in read.texts]])
        done[names[query]] = out
        if count % 25 == 0 or count == len(todo):
            write_atomically(cache, lambda tmp: Path(tmp).write_text(json.dumps(done)))
            print(f"{cache.name}: {count}/{len(todo)} streams read with carried lines", flush=True)
    return {q: done[names[q]] for q in reads}


def has_digit(texts: list[TextBox]) -> bool:
    return bool(digit_filter(normalised_texts(texts, RerankConfig())))


def cost(
    result: dict,
    stages: dict[str, dict],
    policy: Policy,
    fusion_ms: float,
    digit: dict,
    found: dict,
    carried: dict | None,
) -> dict:
    """CPU per frame (ms, mean and p95), frames read, and digit-text frames lost of one policy's run;
    ``stages``: the policy's runtime's per-frame stages (:func:`measure_runtimes`); ``digit``: key -> whether the
    full onnxruntime read of the frame keeps a digit text; ``found``: side -> key -> whether that read
    (of the policy's runtime) does; ``carried``: with carried lines, query -> [CPU s, texts] per frame of
    its stream and the query (:func:`measure_carried`)."""
    per_frame, read, lost, digits = [], 0, 0, 0
    for entry in result["per_query"]:
        keys = [*entry["stream_frames"], entry["query"]]
        starts = entry["stream_starts"]
        for position, (key, was_read, started) in enumerate(zip(keys, entry["stream_reads"], starts)):
            stage = stages[key]
            used = policy.stage(stage["size"], position)
            ms = 1000 * stage["vpr"] + fusion_ms
            kept = found[used][key]
            if was_read and carried is not None:  # this stream's own carried reading
                read_s, texts = carried[entry["query"]][position]
                ms += 1000 * read_s
                kept = has_digit([TextBox.from_dict(t) for t in texts])
            elif was_read:
                ms += 1000 * stage["read"][used][0]
            elif started:  # started beside the VPR branch, cancelled once the frame's retrieval says no
                ms += 1000 * min(stage["read"][used][0], stage["vpr"])
            per_frame.append(ms)
            read += was_read
            digits += digit[key]
            lost += digit[key] and not (was_read and kept)
    return {
        "cpu_ms_mean": round(float(np.mean(per_frame)), 1),
        "cpu_ms_p95": round(float(np.percentile(per_frame, 95)), 1),
        "frames": len(per_frame),
        "read_share": round(read / len(per_frame), 3),
        "digit_frames": digits,
        "digit_frames_lost": lost,
    }


def stage_means(stages: dict[str, dict]) -> dict[str, dict[str, float]]:
    """Runtime -> stage -> mean CPU ms over the frames of ``stages`` (:func:`measure_runtimes`): the VPR
    branch (the same network under every runtime) and each read measured (:func:`stage_label`)."""
    means = {}
    for runtime, by_key in stages.items():
        means[runtime] = {"VPR": round(1000 * float(np.mean([s["vpr"] for s in by_key.values()])), 1)}
        for read in sorted({read for s in by_key.values() for read in s["read"]}, key=stage_read):
            times = [s["read"][read][0] for s in by_key.values() if read in s["read"]]
            means[runtime][stage_label(read)] = round(1000 * float(np.mean(times)), 1)
    return means


def carrier(dataset: Path, stages: dict, extractors: dict, out: Path):
    """:func:`run_set`'s ``carry`` for ``dataset``: :func:`measure_carried` by the policy's runtime, cached
    in ``out/DATASET-carried-RUNTIME.json``."""

    def carry(policy: Policy, reads: dict[str, list[bool] | None]) -> dict[str, list]:
        sizes = {key: stage["size"] for key, stage in stages[policy.runtime].items()}
        cache = out / f"{dataset.name}-carried-{policy.runtime}.json"
        return measure_carried(dataset, reads, cache, extractors[policy.runtime], policy, sizes)

    return carry


def carried_texts(carried: dict[str, list], streams: dict) -> dict[tuple[str, str], list[TextBox]]:
    """(query, frame key) -> what the query's carrying stream read in that frame (:func:`measure_carried`)."""
    return {
        (q, key): [TextBox.from_dict(t) for t in reads[position][1]]
        for q, reads in carried.items()
        for position, (_, key) in enumerate(walk(streams, q))
    }


def run_set(name, dataset, protocols, cache_dir, stages, labelled, queries, carry=None) -> list[dict]:
    """Every policy on one set, each protocol: R@1 and cost; ``stages``: :func:`measure_runtimes`'s
    (the policies of a runtime not measured are left out); ``queries``: the sample reported (None: all);
    the carrying policies only with ``carry`` (:func:`carrier`)."""
    runs = []
    streams = read_streams(dataset)
    reported = queries or sorted(p.name for p in (dataset / "queries").iterdir())
    texts, found = {}, {}  # (runtime, read) -> key -> texts; runtime -> read -> key -> keeps a digit text
    for runtime, measured in stages.items():
        reads = {read for stage in measured.values() for read in stage["read"]}  # each where measured
        for read in reads:
            texts[runtime, read] = {
                key: [TextBox.from_dict(t) for t in stage["read"][read][1]]
                for key, stage in measured.items()
                if read in stage["read"]
            }
        found[runtime] = {read: {k: has_digit(t) for k, t in texts[runtime, read].items()} for read in reads}
    digit = found["onnxruntime"][stage_key(FULL)]
    means = stage_means(stages)
    for label, policy in labelled.items():
        stream, runtime = policy
        if (stream.read_carry and carry is None) or runtime not in stages:
            continue
        otherwise = {  # every frame the policy reads otherwise than the map (none: all as the map is read)
            key: texts[runtime, read][key]
            for key, stage in stages[runtime].items()
            if (read := policy.stage(stage["size"], 1)) != stage_key(FULL)
        }
        model = RUNTIME_MODELS[runtime]
        for protocol, exclude in protocols:
            # stream_texts None: the map's own reading
            evaluated = partial(evaluate, dataset, exclude=exclude, cache_dir=cache_dir, progress=False, stream=True)
            carried = None
            if not stream.read_carry:
                result = evaluated(Config(model=model, stream=stream), stream_texts=otherwise or None)
            else:  # the frames read: every one, or those the policy reads without carried lines
                chosen = dict.fromkeys(reported)
                if stream.read_policy != "always":
                    without = Config(model=model, stream=replace(stream, read_carry=False))
                    plain = evaluated(without, stream_texts=otherwise or None)
                    chosen = {p["query"]: p["stream_reads"] for p in plain["per_query"] if p["query"] in chosen}
                carried = carry(policy, chosen)
                reread = carried_texts(carried, streams)
                result = evaluated(Config(model=model, stream=stream), stream_texts=reread)
                if any(p["stream_reads"] != chosen[p["query"]] for p in result["per_query"] if chosen.get(p["query"])):
                    raise SystemExit(f"{name}, {label}: carrying lines, the policy read other frames than without")
            if queries:
                kept = set(queries)
                result["per_query"] = [p for p in result["per_query"] if p["query"] in kept]
            correct = [p["stream_correct"] for p in result["per_query"]]
            runs.append(
                {
                    "set": name,
                    "protocol": protocol,
                    "policy": label,
                    "runtime": runtime,
                    "queries": len(correct),
                    "stream_R@1": round(100 * float(np.mean(correct)), 2),
                    "stream_correct": int(sum(correct)),
                    "stage_ms": means,
                    **cost(
                        result,
                        stages[runtime],
                        policy,
                        result["latency_ms"]["fusion"],
                        digit,
                        found[runtime],
                        carried,
                    ),
                }
            )
            print(runs[-1], flush=True)
    return runs


def ie_tower_runs(args, labelled: dict[str, Policy], extractors: dict, out: Path) -> list[dict]:
    """Every policy on IE Tower dev's 4-frame streams (and the tune floors', and with --whole-walks the whole
    walks), both protocols."""
    runs = []
    dataset = ie_tower_sets(4)[IE_SETS["dev"]]
    queries = sorted(p.name for p in (dataset / "queries").iterdir())
    if args.queries:
        queries = sorted(random.Random(0).sample(queries, min(args.queries, len(queries))))
    stages = measure_runtimes(stream_frames(dataset, queries), labelled, out / f"{dataset.name}.json", extractors)
    protocols = [("split", None), (f"+-{WINDOW} window", dataset / f"exclude_window{WINDOW}.csv")]
    cache = WORK / "ie-tower" / ".textinplace"  # the maps of benchmarks/ie_tower.py and streams.py
    if not args.queries:  # the gate's settings are chosen on the tune floors (their frames are dev's)
        tune = ie_tower_sets(4)[IE_SETS["tune"]]
        tune_protocols = [("split", None), (f"+-{WINDOW} window", tune / f"exclude_window{WINDOW}.csv")]
        tune_name, carry = f"IE Tower {IE_SETS['tune']}", carrier(tune, stages, extractors, out)
        runs += run_set(tune_name, tune, tune_protocols, cache, stages, labelled, None, carry)
    sample, carry = args.queries and queries, carrier(dataset, stages, extractors, out)
    runs += run_set("IE Tower dev, all 11 floors", dataset, protocols, cache, stages, labelled, sample, carry)
    if args.whole_walks:  # a robot's stream: every earlier frame of the walk (17 on average)
        whole = ie_tower_sets(None)[IE_SETS["dev"]]
        frames = stream_frames(whole, queries)
        stages = measure_runtimes(frames, labelled, out / f"{dataset.name}.json", extractors)  # 4 frames' cache
        window = (f"+-{WINDOW} window", whole / f"exclude_window{WINDOW}.csv")
        name = "IE Tower dev, all 11 floors, whole walks"
        carry = carrier(whole, stages, extractors, out)
        runs += run_set(name, whole, [("split", None), window], cache, stages, labelled, sample, carry)
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--synthetic", type=Path, nargs="*", default=[], help="buildings rendered with --trajectories")
    parser.add_argument("--coarse", default="480,320", help="coarse to fine first-pass sides to compare")
    parser.add_argument("--queries", type=int, default=0, help="a seeded sample of IE Tower queries (0: all)")
    parser.add_argument("--whole-walks", action="store_true", help="also every walk so far (IE Tower, --synthetic)")
    parser.add_argument("--ie-tower", action=argparse.BooleanOptionalAction, default=True, help="the IE Tower sets")
    parser.add_argument(
        "--runtimes", default=",".join(RUNTIME_MODELS), help="the runtimes measured (their policies only)"
    )
    parser.add_argument(
        "--policies", default="", help="a regular expression: only the rows whose label it finds (and the first)"
    )
    parser.add_argument(
        "--line-widths", default="128", help="narrowest recogniser widths to compare (StreamConfig.read_line_width)"
    )
    parser.add_argument("--name", default="stream_cost")
    args = arguments(parser, coarse="320", queries=3, whole_walks=True)
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    sides = [int(s) for s in args.coarse.split(",") if s.strip()]
    runtimes = [r.strip() for r in args.runtimes.split(",") if r.strip()]
    if set(runtimes) - set(RUNTIME_MODELS) or "onnxruntime" not in runtimes:
        raise SystemExit(f"--runtimes {args.runtimes}: choose among {', '.join(RUNTIME_MODELS)}, onnxruntime included")
    every = policies(sides, [int(w) for w in args.line_widths.split(",") if w.strip()])
    first = next(iter(every))  # reading every frame in full: what every row is compared with
    labelled = {
        label: p
        for label, p in every.items()
        if p.runtime in runtimes and (label == first or re.search(args.policies, label))
    }
    extractors = {runtime: Extractor(RUNTIME_MODELS[runtime], side_by_side=False) for runtime in runtimes}  # one thread
    out = WORK / "stream_cost"
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    if args.ie_tower:
        runs += ie_tower_runs(args, labelled, extractors, out)
    for building in args.synthetic:
        walks = sorted(p.name for p in (building / "queries").iterdir())
        sets = [(f"rendered walks {building.name}", building)]
        if args.whole_walks:
            sets.append((f"rendered walks {building.name}, whole walks", walk_set(building, None)))
        for name, walked in sets:
            frames = stream_frames(walked, walks)
            stages = measure_runtimes(frames, labelled, out / f"{building.name}.json", extractors)
            trajectories, carry = [("trajectories", None)], carrier(walked, stages, extractors, out)
            runs += run_set(name, walked, trajectories, building / ".textinplace", stages, labelled, None, carry)
    always = {(r["set"], r["protocol"]): r for r in runs if r["policy"] == next(iter(labelled))}
    rows = []
    for r in runs:
        base = always[(r["set"], r["protocol"])]
        rows.append(
            [
                r["set"],
                r["protocol"],
                r["policy"],
                r["queries"],
                r["stream_R@1"],
                r["stream_correct"] - base["stream_correct"],
                r["cpu_ms_mean"],
                r["cpu_ms_p95"],
                round(r["cpu_ms_mean"] / base["cpu_ms_mean"], 3),
                r["read_share"],
                f"{r['digit_frames_lost']} of {r['digit_frames']}",
            ]
        )
    header = ["set", "protocol", "policy", "queries", "stream R@1", "queries vs always", "CPU ms/frame"]
    header += ["p95 ms", "x always", "frames read", "digit-text frames skipped or lost"]
    load = os.getloadavg()
    means = {r["set"]: r["stage_ms"] for r in runs}
    stages = "; ".join(
        f"{name}: "
        + ", ".join(
            f"{runtime} " + ", ".join(f"{stage} {ms}" for stage, ms in by.items()) for runtime, by in by_runtime.items()
        )
        for name, by_runtime in means.items()
    )
    note = (
        f"\n\nOne thread, process CPU time per stage (VPR branch + the read a policy runs + fusion), each frame "
        f"measured by every runtime in turn, the first changing from frame to frame. Mean ms per stage over each "
        f"set's frames, by runtime (the VPR branch is EfficientNet-Lite0 in onnxruntime under each): {stages}. "
        f"Load average at the end {load[0]:.1f}. `{command()}`"
    )
    payload = {"runs": runs, "load_average": load, "command": command()}
    write(args.name, payload, markdown_table(header, rows) + note)


if __name__ == "__main__":
    main()
