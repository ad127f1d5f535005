"""The text branch's adapter and bridge against the recogniser as shipped: word accuracy on the held-apart
ICDAR 2015 word-train crops, ICDAR 2015 dev end-to-end h-mean and time per image, for off / adapter /
adapter + bridge.

    textinplace train-text ../shared/data/icdar2015-word-train --out runs/bridge/train \\
        --scenes runs/bridge/building-demo-1      # after: textinplace synth runs/bridge/building-demo-1 --seed 1
    python benchmarks/bridge.py --train-dir runs/bridge/train [--det-side 960]
    python benchmarks/bridge.py --overhead 40      # time of the untrained (identity) modules
    python benchmarks/bridge.py --smoke [--overhead 1]   # trains on the smoke words first (one epoch)

The word accuracies come from the training run's report.json (same held-apart split); the end-to-end
numbers are measured here with the weights it wrote.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from common import DATA, WORK, arguments, command, markdown_table, require, write

from textinplace.config import ModelConfig, num_threads
from textinplace.evaluation.spot_eval import evaluate_spotter

LABELS = {"off": "off (PP-OCRv6 as shipped)", "adapter": "adapter", "bridge": "adapter + bridge"}


def overhead(root: Path, det_side: int, images: int) -> None:
    """What the modules cost: untrained (identity) adapter and bridge against off on the first images,
    the same texts read; results/bridge_overhead.{json,md}."""
    import tempfile
    import time

    import numpy as np

    from textinplace.evaluation.spotting import load_icdar_folder
    from textinplace.images import load_image
    from textinplace.text.bridge import TextBranch, load_text_branch
    from textinplace.text.spotter import PPOCRDetector, TextSpotter

    detector = PPOCRDetector(det_side)
    paths = [p for p, _ in load_icdar_folder(root)[:images]]
    loaded = [load_image(p) for p in paths]
    rows, runs, reference = [], [], None
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("off", "adapter", "bridge"):
            branch = None
            if mode != "off":
                TextBranch(mode).save(Path(tmp) / f"{mode}.pt")
                branch = load_text_branch(mode, Path(tmp) / f"{mode}.pt")
            spotter = TextSpotter(detector, ModelConfig.rec_min_score, True, branch)
            spotter.spot(loaded[0])  # warm-up
            seconds, texts = [], []
            for image in loaded:
                start = time.perf_counter()
                texts.append([b.text for b in spotter.spot(image)])
                seconds.append(time.perf_counter() - start)
            reference = texts if reference is None else reference
            ms = round(1000 * float(np.mean(seconds)), 1)
            runs.append({"mode": mode, "ms_per_image": ms, "same_texts_as_off": texts == reference})
            rows.append([LABELS[mode] + (" (untrained)" if branch else ""), ms, texts == reference])
            print(rows[-1], flush=True)
    note = (
        f"\n\nFirst {images} ICDAR 2015 dev images, det side {det_side}, {num_threads()} thread(s). off runs "
        "rapidocr's own recogniser session; the branch rows run the recogniser body in onnxruntime (the "
        "project's session settings), then the modules and the CTC head in torch.\n\nCommand: `python "
        f"benchmarks/bridge.py --overhead {images}`"
    )
    payload = {"command": " ".join(sys.argv), "threads": num_threads(), "runs": runs}
    write("bridge_overhead", payload, markdown_table(["text branch", "ms/img", "same texts as off"], rows) + note)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train-dir", type=Path, help="the train-text output folder")
    parser.add_argument("--overhead", type=int, default=0, help="only time untrained modules on N images")
    parser.add_argument("--det-side", type=int, default=ModelConfig.det_side)
    parser.add_argument("--modes", default="off,adapter,bridge")
    parser.add_argument("--name", default="bridge", help="results/NAME.json and .md")
    args = arguments(parser, train_dir=WORK / "bridge-train", det_side=320)
    root = require(DATA / "icdar2015-dev")
    if args.overhead:
        return overhead(root, args.det_side, args.overhead)
    if args.train_dir is None:
        parser.error("--train-dir is required (the train-text output folder)")
    if args.smoke and not (args.train_dir / "report.json").is_file():  # the docstring's train-text, tiny
        words = str(require(DATA / "icdar2015-word-train"))
        train_text = ["train-text", words, "--out", str(args.train_dir), "--epochs", "1"]
        textinplace = Path(sys.executable).with_name("textinplace")
        subprocess.run([str(textinplace), *train_text, "--pairs", "4", "--det-side", str(args.det_side)], check=True)
    report = json.loads((args.train_dir / "report.json").read_text())
    rows, runs = [], []
    for mode in args.modes.split(","):
        weights = report["weights"].get(mode) if mode != "off" else None
        model = ModelConfig(det_side=args.det_side, text_branch=mode, text_weights=weights)
        result = evaluate_spotter(root, model, progress=False)
        words = report["held_apart"][mode]
        runs.append({"mode": mode, "weights": weights, "word_accuracy": words, **result})
        rows.append(
            [LABELS[mode], words["accuracy"], words["accuracy_nocase"]]
            + [round(100 * result[k], 1) for k in ("det_hmean", "e2e_precision", "e2e_recall", "e2e_hmean")]
            + [result["ms_per_image"]]
        )
        print(rows[-1], flush=True)
    header = ["text branch", "word acc %", "word acc (no case) %", "det H", "e2e P", "e2e R", "e2e H", "ms/img"]
    split = report["split"]
    note = (
        f"\n\nHeld-apart crops: {split['held_apart']} of ICDAR 2015 word-train (fixed split, seed 0); trained on "
        f"{split['train']} samples ({split.get('pairs', 0)} of them two-word lines made from the training crops; "
        f"+ {split['scene_words']} synthetic scene words for the bridge), epoch picked on "
        f"{split['val']} more. ICDAR 2015 dev = test images 1-250, IoU 0.5, no lexicon, words, det side "
        f"{args.det_side}; {num_threads()} thread(s).\n\nCommand: `{command()}`"
    )
    payload = {"command": " ".join(sys.argv), "threads": num_threads(), "split": split, "runs": runs}
    payload["training_history"] = report["history"]
    write(args.name, payload, markdown_table(header, rows) + note)


if __name__ == "__main__":
    main()
