"""The service with streams (issue 26): answers per second for one client that posts IE Tower dev walks
frame by frame (``POST /v1/localize?stream=ID``), reading every frame against the map gate (the default),
with the detector on onnxruntime and on OpenVINO (``ModelConfig.det_runtime``, a map each), each on a
quiet machine and beside one busy process, side by side in one run.

    TEXTINPLACE_WORK=runs/benchmarks python benchmarks/serving_streams.py [--walks 24] [--policies always,map,map+start]
        [--runtimes onnxruntime,openvino]

The walks are IE Tower dev's 4-frame streams and their queries, one per video (a seeded sample). The
served map is the dev gallery without every image those walks' frames may not retrieve (each frame's
+-5 window of its own video, the frames themselves): what a robot's map of the other places holds, so
that no frame is answered with itself and the gate cannot look up the frame's own reading. Per policy
and load: answers per second, the latency per frame (p50,
p95), the service process's CPU per frame, the frames read, the queries' floor R@1 and the queries whose
answer differs from reading every frame on the quiet machine. The service runs with one worker and one
thread (``TEXTINPLACE_THREADS=1``); the busy process is ``python -c "while True: pass"``. On the quiet
machine each frame is also pushed, right after the service answered it, to a
:class:`~textinplace.stream.Stream` in this process ("in process (no HTTP)", since round 18): the
service's own cost per frame is the difference. Answers per second: the frames over the seconds they
took (since round 18; before, over the whole sequence's wall time, which the client's own work between
requests added to). Since round 19 every way of answering (policy, runtime; service and in process) runs
at once, each service waiting idle while another answers, and the walks go to each way in turn, walk by
walk: the machine's speed drifted by more than the policies differ over a run of one way after the other.
``always`` reads every frame as round 9 did, each text line padded to rapidocr's 320, whatever
``StreamConfig.read_line_width``'s default (round 20); the other policies read with the default.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import os
import random
import shutil
import time
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
from common import WORK, arguments, busy_process, command, markdown_table, taking_turns, write
from serving import load_average, start_service
from streams import IE_SETS, WINDOW, ie_tower_sets

from textinplace.api import Localizer, build_map
from textinplace.config import RUNTIMES, ModelConfig, StreamConfig
from textinplace.datasets.layout import parse_pose, read_streams
from textinplace.images import load_image
from textinplace.mapstore import MapStore
from textinplace.stream import Stream
from textinplace.text.recognizer import MIN_WIDTH as PADDED


def sample_walks(dataset: Path, count: int) -> list[tuple[str, list[tuple[str, float]]]]:
    """``count`` walks, one per video (seeded): (query key, [(side/key, timestamp s)] its frames then itself)."""
    streams = read_streams(dataset)
    by_video: dict[str, str] = {}
    for query in sorted(streams):
        by_video.setdefault(query.rsplit("_frame_", 1)[0], query)
    chosen = sorted(random.Random(0).sample(sorted(by_video.values()), min(count, len(by_video))))
    walks = []
    for query in chosen:
        frames = streams[query]
        last = max(frames.seconds) + 1.0
        timed = [(f"{side}/{key}", last - s) for (side, key), s in zip(frames.frames, frames.seconds)]
        walks.append((query, [*timed, (f"queries/{query}", last)]))
    return walks


def served_map(dataset: Path, walks, out: Path, model: ModelConfig) -> tuple[Path, int]:
    """A copy of the dataset's cached map of ``model`` (built when absent) without the images the walks'
    frames may not retrieve; (its folder, the images it holds)."""
    target = out / f"map-{model.fingerprint()}-{len(walks)}"
    if not target.is_dir():
        cached = WORK / "ie-tower" / ".textinplace" / f"database-{model.fingerprint()}"
        partial = target.with_name(target.name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        if cached.is_dir():
            shutil.copytree(cached, partial)
        else:
            build_map(dataset / "database", partial, model, progress=False)
        names = {key.split("/", 1)[1] for _, frames in walks for key, _ in frames}
        with (dataset / f"exclude_window{WINDOW}.csv").open(newline="") as handle:
            left_out = {row["database_name"] for row in csv.DictReader(handle) if row["query_name"] in names}
        store = MapStore.open(partial)
        keys = {r.key for r in store.records()}
        store.remove(sorted((left_out | names) & keys), "serving_streams: the sampled walks' exclusions")
        store.close()
        partial.rename(target)
    store = MapStore.open(target)
    images = len(store.records())
    store.close()
    return target, images


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Timing:
    """One way of answering a sequence of frames: per frame its seconds and whether it read, and the CPU
    seconds its process spent on them."""

    def __init__(self):
        self.latencies, self.cpu_s, self.read, self.answers = [], 0.0, 0, {}

    def add(self, key: str, seconds: float, read: bool, floor: int) -> None:
        self.latencies.append(seconds)
        self.read += read
        if key.startswith("queries/"):
            self.answers[key.split("/", 1)[1]] = floor

    def summary(self) -> dict:
        """Answers per second (frames / their seconds), latency p50 / p95, CPU ms a frame, frames read, the
        queries' answered floors."""
        ms, frames = 1000 * np.array(self.latencies), len(self.latencies)
        return {
            "frames": frames,
            "answers_per_s": round(frames / sum(self.latencies), 2),
            "p50_ms": round(float(np.percentile(ms, 50)), 1),
            "p95_ms": round(float(np.percentile(ms, 95)), 1),
            "cpu_ms_per_frame": round(1000 * self.cpu_s / frames, 1),
            "frames_read": self.read,
            "answers": self.answers,
        }


class Way:
    """One way of answering the walks: a service of one read policy on one runtime's map and, on the quiet
    machine, the same policy in a :class:`~textinplace.stream.Stream` of this process (no HTTP)."""

    def __init__(self, policy: str, runtime: str, map_dir: Path, log: Path, busy: bool):
        self.policy, self.runtime = policy, runtime
        name, _, ahead = policy.partition("+")
        ahead = ahead or "off"
        width = PADDED if name == "always" else StreamConfig().read_line_width  # always: as round 9 read
        options = ("--read-policy", name, "--read-ahead", ahead, "--read-line-width", str(width))
        self.process, url = start_service(map_dir, 1, log, options)
        self.client = httpx.Client(base_url=url, timeout=300)
        config = StreamConfig(read_policy=name, read_ahead=ahead, read_line_width=width)
        self.local = None if busy else Localizer(map_dir, stream=config)
        self.served, self.pushed, self.streams = Timing(), Timing(), {}
        self.service_cpu_s = cpu_seconds(self.process.pid)  # from the warm query on (:meth:`warm`)

    def warm(self, image: bytes, path: Path) -> None:
        """One single query each way (models loaded, first shapes run), then the service's CPU from here on."""
        self.client.post("/v1/localize", files={"image": ("w.jpg", image)}).raise_for_status()
        if self.local is not None:
            self.local.localize(load_image(path))
        self.service_cpu_s = cpu_seconds(self.process.pid)

    def walk(self, stream: str, frames: list[tuple[str, float]], images: dict[str, bytes], dataset: Path) -> None:
        """One walk's frames in order as stream ``stream``: each posted, then pushed in process right after
        the service answered it (so that a drift of the machine's speed falls on both)."""
        for key, timestamp in frames:
            start_s = time.perf_counter()
            response = self.client.post(
                "/v1/localize",
                params={"stream": stream, "timestamp": timestamp},
                files={"image": (Path(key).name, images[key])},
            )
            seconds = time.perf_counter() - start_s
            response.raise_for_status()
            answer = response.json()
            self.served.add(key, seconds, answer["seconds"].get("sts", 0.0) > 0, answer["floor"])
            if self.local is not None:
                cpu_s, start_s = time.process_time(), time.perf_counter()
                here = self.streams.setdefault(stream, Stream(self.local)).push(dataset / key, timestamp)
                seconds = time.perf_counter() - start_s
                self.pushed.cpu_s += time.process_time() - cpu_s
                self.pushed.add(key, seconds, here.seconds.get("sts", 0.0) > 0, here.floor)

    def close(self) -> None:
        """The service stopped, its CPU counted from :meth:`warm` to here: what it does after a reply too
        (the other ways' services wait idle meanwhile)."""
        self.served.cpu_s = cpu_seconds(self.process.pid) - self.service_cpu_s
        self.client.close()
        self.process.terminate()
        self.process.wait(60)
        if self.local is not None:
            self.local.store.close()

    def results(self) -> tuple[dict, dict | None]:
        """The service's and the in-process timings (None on the busy machine)."""
        return self.served.summary(), self.pushed.summary() if self.local is not None else None


def post_walks(ways: list[Way], dataset: Path, walks) -> None:
    """Every walk's frames, one stream each, from one client, to every way in turn, walk by walk (walk n
    starts with way n mod the ways, so none always follows the same other): a drift of the machine's
    speed over the run falls on every way alike (since round 19; before, one way after the other)."""
    images = {key: (dataset / key).read_bytes() for _, timed in walks for key, _ in timed}
    first = walks[0][1][0][0]
    for way in ways:
        way.warm(images[first], dataset / first)
    for n, (_, timed) in enumerate(walks):
        for way in taking_turns(ways, n):
            way.walk(f"walk{n}", timed, images, dataset)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--walks", type=int, default=24, help="walks posted (one per video)")
    parser.add_argument(
        "--policies",
        default="always,{0},{0}+decide,{0}+start".format(StreamConfig().read_policy),
        help="read policies compared (policy+decide, policy+start: with --read-ahead decide or start)",
    )
    parser.add_argument("--runtimes", default=",".join(RUNTIMES), help="detector runtimes compared (each its own map)")
    parser.add_argument("--name", default="serving_streams")
    args = arguments(parser, walks=2)
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    out = WORK / "serving_streams"
    out.mkdir(parents=True, exist_ok=True)
    dataset = ie_tower_sets(4)[IE_SETS["dev"]]
    walks = sample_walks(dataset, args.walks)
    maps = {
        runtime: served_map(dataset, walks, out, replace(ModelConfig(), det_runtime=runtime))
        for runtime in args.runtimes.split(",")
    }
    images = next(iter(maps.values()))[1]  # the same images in each
    truth = {query: parse_pose(query).floor for query, _ in walks}
    phases = []
    for busy in (False, True):
        spinner = busy_process() if busy else None
        ways = []
        try:
            for runtime, policy in itertools.product(maps, args.policies.split(",")):
                ways.append(Way(policy, runtime, maps[runtime][0], out / f"service-{len(ways)}.log", busy))
            post_walks(ways, dataset, walks)
            load = load_average()  # over the walks (the 1-minute figure), not the services' start
        finally:
            for way in ways:
                way.close()
            if spinner is not None:
                spinner.kill()
        for way in ways:
            served, pushed = way.results()
            for where, result in (("service", served), ("in process", pushed)):
                if result is not None:  # in process: on the quiet machine only
                    phases.append(
                        {"policy": way.policy, "runtime": way.runtime, "busy": busy, "where": where}
                        | {"load_average": load, **result}
                    )
                    print({k: v for k, v in phases[-1].items() if k != "answers"}, flush=True)
    base = phases[0]
    rows = []
    for phase in phases:
        idle = next(
            p
            for p in phases
            if (p["policy"], p["runtime"], p["where"], p["busy"])
            == (phase["policy"], phase["runtime"], phase["where"], False)
        )
        correct = sum(phase["answers"][q] == truth[q] for q in truth)
        differ = sum(phase["answers"][q] != base["answers"][q] for q in truth)
        rows.append(
            [
                phase["policy"],
                phase["runtime"],
                ("one busy process" if phase["busy"] else "quiet")
                + (", in process (no HTTP)" if phase["where"] == "in process" else ""),
                phase["frames"],
                phase["answers_per_s"],
                round(phase["answers_per_s"] / base["answers_per_s"], 2),
                phase["p50_ms"],
                phase["p95_ms"],
                round(phase["p50_ms"] / idle["p50_ms"], 2),
                phase["cpu_ms_per_frame"],
                f"{phase['frames_read']} of {phase['frames']}",
                f"{round(100 * correct / len(truth), 1)} ({correct} of {len(truth)})",
                differ,
            ]
        )
    header = [
        "read policy",
        "detector runtime",
        "machine",
        "frames",
        "answers/s",
        "x always, quiet",
        "p50 ms",
        "p95 ms",
    ]
    header += ["p50 x quiet", "service CPU ms/frame", "frames read", "query floor R@1", "answers differing"]
    note = (
        f"\n\n{len(walks)} walks of 5 frames, one client, one worker, one thread; the served map holds {images} "
        f"images (the walks' exclusions removed). `{command()}`"
    )
    payload = {"map_images": images, "walks": [q for q, _ in walks], "phases": phases, "command": command()}
    write(args.name, payload, markdown_table(header, rows) + note)


if __name__ == "__main__":
    main()
