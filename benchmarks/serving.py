"""The localisation service on loopback: requests/s and p50/p95 latency at 1, 2 and 4 concurrent clients,
beside one `textinplace localize` call (a process that loads the networks for one photo), and the
serving process's memory.

    TEXTINPLACE_WORK=/work/runs/benchmarks python benchmarks/serving.py [--map MAP_DIR --queries DIR]

Without ``--map`` it renders the synthetic ``tiny`` building (seed 0) once under $TEXTINPLACE_WORK/serving
and maps it with the default configuration. The CLI calls run between the load levels (interleaved),
so both see the same machine load; ``uptime`` load averages are recorded before and after.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict
from pathlib import Path

import httpx
import numpy as np
from common import SMOKE_BUILDING, WORK, arguments, markdown_table, write

from textinplace.api import build_map
from textinplace.config import Config, ServiceConfig
from textinplace.datasets.layout import list_images
from textinplace.demo import ensure_building
from textinplace.mapstore import MapStore

TEXTINPLACE = Path(sys.executable).with_name("textinplace")


def load_average() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def memory_mb(pid: int) -> dict[str, float]:
    """Resident and peak resident memory of a process (MB), from /proc."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    return {name: round(int(fields[key].split()[0]) / 1024, 1) for name, key in (("rss", "VmRSS"), ("peak", "VmHWM"))}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start_service(
    map_dir: Path, workers: int, log: Path, options: tuple[str, ...] = ()
) -> tuple[subprocess.Popen, str]:
    """``textinplace serve MAP_DIR`` (with ``options``) on a free loopback port, once /healthz answers."""
    port = free_port()
    command = [str(TEXTINPLACE), "serve", str(map_dir), "--port", str(port), "--workers", str(workers), "--queue", "16"]
    command += options
    with log.open("wb") as output:
        process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    began = time.monotonic()
    while time.monotonic() - began < 300:
        if process.poll() is not None:
            raise SystemExit(f"the service exited:\n{log.read_text()}")
        try:
            if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                return process, url
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    process.kill()
    raise SystemExit("the service did not start in 300 s")


def run_level(url: str, photos: list[bytes], clients: int, requests: int) -> dict:
    """``requests`` POST /v1/localize calls spread over ``clients`` threads (each one connection)."""
    latencies: list[float] = []
    statuses: list[int] = []
    counter = iter(range(requests))
    lock = threading.Lock()

    def client() -> None:
        with httpx.Client(base_url=url, timeout=300) as session:
            while True:
                with lock:
                    number = next(counter, None)
                if number is None:
                    return
                start = time.perf_counter()
                response = session.post("/v1/localize", files={"image": ("q.jpg", photos[number % len(photos)])})
                latencies.append(time.perf_counter() - start)
                statuses.append(response.status_code)

    began = time.perf_counter()
    threads = [threading.Thread(target=client) for _ in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - began
    ms = np.array(latencies) * 1000
    return {
        "clients": clients,
        "requests": requests,
        "ok": statuses.count(200),
        "rejected_503": statuses.count(503),
        "requests_per_s": round(requests / wall, 2),
        "p50_ms": round(float(np.percentile(ms, 50)), 1),
        "p95_ms": round(float(np.percentile(ms, 95)), 1),
    }


def cli_call(map_dir: Path, photo: Path) -> float:
    """Seconds of one `textinplace localize MAP PHOTO --json` (process start, loading, one photo)."""
    start = time.perf_counter()
    subprocess.run([str(TEXTINPLACE), "localize", str(map_dir), str(photo), "--json"], check=True, capture_output=True)
    return time.perf_counter() - start


def default_map(building: Path) -> tuple[Path, Path]:
    building = ensure_building(building, "tiny", 0)
    model = Config().model
    map_dir = WORK / "serving" / f"map-{model.fingerprint()}"
    build_map(building / "database", map_dir, model)
    return map_dir, building / "queries"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", type=Path, help="a map to serve (default: the synthetic tiny building)")
    parser.add_argument("--queries", type=Path, help="its query photos (with --map)")
    parser.add_argument(
        "--building",
        type=Path,
        default=WORK / "serving" / "building-tiny-0",
        help="without --map: rendered when absent",
    )
    parser.add_argument("--levels", default="1,2,4", help="concurrent clients per level")
    parser.add_argument("--requests", type=int, default=24, help="requests per level")
    parser.add_argument("--workers", type=int, default=ServiceConfig().workers, help="the service's pool")
    parser.add_argument("--photos", type=int, default=8, help="distinct query photos cycled through")
    parser.add_argument("--name", default="serving", help="results/NAME.json and .md")
    args = arguments(parser, building=SMOKE_BUILDING, levels="1", requests=2, photos=1)
    map_dir, queries = (args.map, args.queries) if args.map else default_map(args.building)
    store = MapStore.open(map_dir)
    model = store.model
    store.close()
    photo_files = list_images(queries)[: args.photos]
    photos = [p.read_bytes() for p in photo_files]
    load_before = load_average()
    (WORK / "serving").mkdir(parents=True, exist_ok=True)
    process, url = start_service(map_dir, args.workers, WORK / "serving" / "service.log")
    try:
        idle = memory_mb(process.pid)
        run_level(url, photos, 1, 2)  # warm-up
        levels, cli_seconds = [], []
        for clients in (int(c) for c in args.levels.split(",")):
            cli_seconds.append(cli_call(map_dir, photo_files[0]))
            levels.append({**run_level(url, photos, clients, args.requests), "memory_mb": memory_mb(process.pid)})
        cli_seconds.append(cli_call(map_dir, photo_files[0]))
        images = httpx.get(url + "/v1/map", timeout=30).json()["images"]
    finally:
        process.terminate()
        process.wait(60)
    columns = ("clients", "requests", "ok", "requests_per_s", "p50_ms", "p95_ms")
    rows = [[level[c] for c in columns] + [level["memory_mb"]["rss"]] for level in levels]
    rows.append(
        [
            "CLI (1 call)",
            len(cli_seconds),
            len(cli_seconds),
            round(1 / np.median(cli_seconds), 2),
            round(1000 * float(np.median(cli_seconds)), 1),
            round(1000 * float(np.max(cli_seconds)), 1),
            "-",
        ]
    )
    table = markdown_table(["clients", "requests", "200", "requests/s", "p50 ms", "p95 ms", "service RSS MB"], rows)
    payload = {
        "map": map_dir.name,
        "map_images": images,
        "model": asdict(model),
        "workers": args.workers,
        "threads": os.environ.get("TEXTINPLACE_THREADS", "every core"),
        "levels": levels,
        "cli_seconds": [round(s, 3) for s in cli_seconds],
        "memory_idle_mb": idle,
        "memory_peak_mb": levels[-1]["memory_mb"]["peak"],
        "load_average_before": load_before,
        "load_average_after": load_average(),
    }
    write(args.name, payload, table)


if __name__ == "__main__":
    main()
