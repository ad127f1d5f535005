"""The real service for tests: a small drawn two-floor map and `textinplace serve` in a subprocess on a
free loopback port, talked to over HTTP."""

from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
from PIL import Image
from scenes import write_two_floor_dataset

from textinplace.api import build_map
from textinplace.config import ModelConfig

# the shared backbone at a small detector side: about 0.3 s a query on two busy cores, and it still
# reads the drawn door plates
TEST_MODEL = ModelConfig(backbone="ppocr", det_side=320)
TEXTINPLACE = Path(sys.executable).with_name("textinplace")


def build_test_map(root: Path) -> tuple[Path, Path]:
    """(dataset, map): the two-floor scenes of :func:`scenes.write_two_floor_dataset` and their map."""
    dataset = write_two_floor_dataset(root / "scenes")
    build_map(dataset / "database", root / "map", TEST_MODEL, progress=False)
    return dataset, root / "map"


def copy_map(map_dir: Path, to: Path) -> Path:
    """A copy of a map to serve (a test that adds images leaves the original alone)."""
    shutil.copytree(map_dir, to)
    return to


def encode(image: np.ndarray, kind: str = "JPEG") -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format=kind)
    return buffer.getvalue()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass
class Service:
    url: str
    process: subprocess.Popen
    log: Path

    def client(self, token: str | None = None, timeout: float = 120.0) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def stacks(self, tail: int = 20000) -> str:
        """The end of the service's log after it printed every thread's stack (SIGUSR1): for the message
        of a test whose requests got no answer."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGUSR1)
            time.sleep(2)
        return self.log.read_text(errors="replace")[-tail:]


def serve_command(map_dir: Path, *options: str) -> list[str]:
    return [str(TEXTINPLACE), "--threads", "1", "serve", str(map_dir), *options]


@contextmanager
def running_service(
    map_dir: Path, log: Path, *options: str, env: dict[str, str] | None = None, start_timeout_s: float = 180.0
) -> Iterator[Service]:
    """`textinplace serve MAP_DIR OPTIONS` on a free port until /healthz answers; stopped afterwards."""
    port = free_port()
    with log.open("wb") as output:
        process = subprocess.Popen(
            serve_command(map_dir, "--port", str(port), *options),
            stdout=output,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})},
        )
    service = Service(f"http://127.0.0.1:{port}", process, log)
    try:
        deadline = time.monotonic() + start_timeout_s
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"the service exited with {process.returncode}:\n{log.read_text()}")
            try:
                if httpx.get(f"{service.url}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the service did not start in {start_timeout_s} s:\n{log.read_text()}")
            time.sleep(0.3)
        yield service
    finally:
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
