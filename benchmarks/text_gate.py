"""A text gate (issue 26's groundwork): how often a cheap low-resolution detector pass finds no text
region, so that the full read could be skipped, and how many frames with a digit text it would miss.

    python benchmarks/text_gate.py [--frames 300] [--sides 320,480] [--seed 0]

Frames: a seeded sample of IE Tower dev (gallery and query frames, 1280x720). Each is read in full as
the default does (the 960 px detector pass and the recogniser: what a stream reads today) and passed
through the detector alone at each gate side; a gate passes when at least ``px`` pixels of that pass's
probability map exceed ``thresh``. Columns: the share of frames the gate passes, its recall of the
frames whose full read keeps a digit text (what re-ranking uses) and of those with any text, and the
CPU milliseconds per frame (process time, one thread) of the gate pass and of the full read.
"""

from __future__ import annotations

import argparse
import os
import random
import time

import numpy as np
from common import DATA, arguments, command, markdown_table, require, write

from textinplace.api import normalised_texts
from textinplace.config import ModelConfig, RerankConfig
from textinplace.images import load_image
from textinplace.text.filters import digit_filter
from textinplace.text.spotter import PPOCRDetector, TextSpotter

GATES = [(0.3, 1), (0.5, 4), (0.7, 10)]  # (probability threshold, pixels above it)


def cpu(call, *args):
    """(result, CPU seconds of this process) of ``call(*args)``."""
    start = time.process_time()
    result = call(*args)
    return result, time.process_time() - start


def gate_map(detector: PPOCRDetector, image: np.ndarray, side: int) -> np.ndarray:
    """The detector's probability map (H', W') of an RGB (H, W, 3) image at longer side ``side``."""
    return detector.whole_probability(detector.prepare(image, side))[0, 0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--sides", default="320,480", help="gate passes' longer sides (px)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="text_gate")
    args = arguments(parser, frames=4, sides="320")
    os.environ.setdefault("TEXTINPLACE_THREADS", "1")
    tower = require(DATA / "ie-tower-dev")
    paths = sorted((tower / "processed_frames").rglob("*.jpg"))
    sample = random.Random(args.seed).sample(paths, min(args.frames, len(paths)))
    model = ModelConfig()
    detector = PPOCRDetector.for_model(model)
    spotter = TextSpotter.from_config(model, detector)
    sides = [int(s) for s in args.sides.split(",")]
    frames, read_s, gate_s = [], [], {side: [] for side in sides}
    for path in sample:
        image = load_image(path)
        texts, seconds = cpu(spotter.spot, image)
        read_s.append(seconds)
        maps = {}
        for side in sides:
            maps[side], seconds = cpu(gate_map, detector, image, side)
            gate_s[side].append(seconds)
        digit = bool(digit_filter(normalised_texts(texts, RerankConfig())))
        frames.append({"digit": digit, "any": bool(texts), "maps": maps})
    digit = np.array([f["digit"] for f in frames])
    any_text = np.array([f["any"] for f in frames])
    rows, runs = [], []
    for side in sides:
        for thresh, pixels in GATES:
            passed = np.array([int((f["maps"][side] > thresh).sum()) >= pixels for f in frames])
            run = {
                "side": side,
                "thresh": thresh,
                "pixels": pixels,
                "pass_share": round(float(passed.mean()), 3),
                "digit_recall": round(float(passed[digit].mean()), 3) if digit.any() else None,
                "any_text_recall": round(float(passed[any_text].mean()), 3) if any_text.any() else None,
                "gate_cpu_ms": round(1000 * float(np.mean(gate_s[side])), 1),
            }
            runs.append(run)
            rows.append(list(run.values()))
    read_ms = round(1000 * float(np.mean(read_s)), 1)
    payload = {
        "frames": len(frames),
        "frames_with_digit_text": int(digit.sum()),
        "frames_with_text": int(any_text.sum()),
        "full_read_cpu_ms": read_ms,
        "load_average": os.getloadavg(),
        "runs": runs,
        "command": command(),
    }
    header = ["gate side", "thresh", "pixels", "frames passed", "recall: digit-text frames", "recall: text frames"]
    header += ["gate CPU ms/frame"]
    note = (
        f"\n\n{len(frames)} IE Tower dev frames, {int(digit.sum())} with a digit text and {int(any_text.sum())} "
        f"with any text after the full read ({read_ms} CPU ms/frame). `{command()}`"
    )
    write(args.name, payload, markdown_table(header, rows) + note)


if __name__ == "__main__":
    main()
