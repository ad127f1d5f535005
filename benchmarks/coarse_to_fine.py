"""Coarse to fine reading (issue 12): a detector pass at one side over the whole frame, then a pass at the
detector side only where it finds text, against the full pass everywhere; side by side on ICDAR 2015 dev,
on IE Tower dev's query frames and on a rendered building's queries.

    python benchmarks/coarse_to_fine.py [--coarse 0,480,640,960@1600] [--dilation on,off] [--icdar 250]
        [--ie-tower 212] [--synthetic runs/benchmarks/building-full-0] [--synthetic-every 5]

``--coarse`` entries are ``C`` (a coarse pass at side C, 0 for none, then the default detector side) or
``C@F`` (then side F: ``960@1600`` re-reads the text regions of the default's pass at 1600 px, for small
plates; ``0@1600`` is the full pass at 1600). For each detector setting (x ``det_dilation``, the rest the
default configuration) the project's own spotter reads every image; the settings take turns image by
image (alternating which goes first), so each sees the same machine load, and the text stage's seconds
per image are timed. ICDAR: words, IoU >= 0.5, no lexicon. IE Tower: how many query frames keep a text
with a digit and how many read exactly the texts of the first setting. The rendered building (every
``--synthetic-every``-th query): how many keep a digit text as re-ranking keeps it (confidence at least
``RerankConfig.min_text_score``, a bare number ``bare_number_min_score``, the digits filter), and how
many of those whose ground truth shows a legible word with a digit.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from common import (
    DATA,
    SMOKE_BUILDING,
    arguments,
    command,
    digit_texts_in_view,
    ie_tower_dataset,
    kept_digit_texts,
    markdown_table,
    require,
    write,
)

from textinplace.config import ModelConfig
from textinplace.datasets.layout import list_images
from textinplace.evaluation.spotting import evaluate_spotting, load_icdar_folder, read_icdar_gt
from textinplace.images import load_image
from textinplace.text.spotter import PPOCRDetector, TextSpotter


def read_all(spotters: dict[str, TextSpotter], paths: list) -> tuple[dict[str, list], dict[str, list[float]]]:
    """Every spotter's texts (TextBox lists) and seconds per image, taking turns image by image."""
    texts: dict[str, list] = {name: [] for name in spotters}
    seconds: dict[str, list[float]] = {name: [] for name in spotters}
    names = list(spotters)
    for i, path in enumerate(paths):
        image = load_image(path)
        for name in names if i % 2 == 0 else names[::-1]:
            start = time.perf_counter()
            texts[name].append(spotters[name].spot(image))
            seconds[name].append(time.perf_counter() - start)
    return texts, seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--coarse", default="0,480,640", help="C or C@F entries (0: the full pass only)")
    parser.add_argument(
        "--dilation",
        default="on" if ModelConfig.det_dilation else "off",
        help="det_dilation values to compare: on, off or on,off (default: the default's)",
    )
    parser.add_argument("--icdar", type=int, default=250, help="ICDAR 2015 dev images (0: skip)")
    parser.add_argument("--ie-tower", type=int, default=212, help="IE Tower dev query frames (0: skip)")
    parser.add_argument("--synthetic", type=Path, help="a rendered building (its queries/ and gts/queries/)")
    parser.add_argument("--synthetic-every", type=int, default=5, help="read every N-th of its queries")
    parser.add_argument("--name", default="coarse_to_fine")
    args = arguments(parser, coarse="0@480,320@480", icdar=1, ie_tower=1, synthetic=SMOKE_BUILDING, synthetic_every=4)
    models = {}
    for dilation in args.dilation.split(","):
        for entry in args.coarse.split(","):
            coarse, _, fine = entry.partition("@")
            side = int(fine or ModelConfig.det_side)
            passes = f"coarse {coarse} then {side}" if int(coarse) else f"full pass {side}"
            models[f"{passes}, dilation {dilation}"] = replace(
                ModelConfig(), det_coarse_side=int(coarse), det_side=side, det_dilation=dilation == "on"
            )
    spotters = {name: TextSpotter.from_config(m, PPOCRDetector.for_model(m)) for name, m in models.items()}
    reference = next(iter(models))
    runs = {name: {"model": m.text_settings()} for name, m in models.items()}
    loads = [os.getloadavg()[0]]
    if args.icdar:
        pairs = load_icdar_folder(require(DATA / "icdar2015-dev"))[: args.icdar]
        truths = [read_icdar_gt(gt) for _, gt in pairs]
        texts, seconds = read_all(spotters, [image for image, _ in pairs])
        for name in spotters:
            predictions = [[(np.asarray(b.quad, np.float32), b.text) for b in boxes] for boxes in texts[name]]
            result = evaluate_spotting(predictions, truths)
            runs[name]["icdar"] = {k: round(100 * result[k], 1) for k in ("det_hmean", "e2e_hmean")}
            runs[name]["icdar"]["ms"] = round(1000 * float(np.median(seconds[name])), 1)
        loads.append(os.getloadavg()[0])
    if args.ie_tower:
        queries = ie_tower_dataset() / "queries"
        texts, seconds = read_all(spotters, list_images(queries)[: args.ie_tower])
        words = {name: [[b.text for b in boxes] for boxes in texts[name]] for name in spotters}
        for name in spotters:
            runs[name]["ie_tower"] = {
                "frames_with_digit_text": sum(any(c.isdigit() for w in f for c in w) for f in words[name]),
                "frames_as_full_pass": sum(a == b for a, b in zip(words[name], words[reference])),
                "ms": round(1000 * float(np.median(seconds[name])), 1),
            }
        loads.append(os.getloadavg()[0])
    if args.synthetic:
        queries = list_images(require(args.synthetic / "queries"))[:: args.synthetic_every]
        texts, seconds = read_all(spotters, queries)
        for name in spotters:
            per_query = [
                {"query": path.name, "query_texts": kept_digit_texts(boxes)}
                for path, boxes in zip(queries, texts[name])
            ]
            runs[name]["synthetic"] = {
                "queries": len(queries),
                "keeping_digit_text": sum(bool(p["query_texts"]) for p in per_query),
                **digit_texts_in_view(args.synthetic, per_query),
                "ms": round(1000 * float(np.median(seconds[name])), 1),
            }
        loads.append(os.getloadavg()[0])
    rows = []
    for name, run in runs.items():
        icdar, tower, synth = run.get("icdar", {}), run.get("ie_tower", {}), run.get("synthetic", {})
        rows.append(
            [
                name,
                icdar.get("det_hmean"),
                icdar.get("e2e_hmean"),
                icdar.get("ms"),
                tower.get("frames_with_digit_text"),
                tower.get("frames_as_full_pass"),
                tower.get("ms"),
                synth.get("keeping_digit_text"),
                f"{synth['of_them_keeping_text']} of {synth['queries_with_digit_in_view']}" if synth else None,
                synth.get("ms"),
            ]
        )
    header = [
        "detector",
        "ICDAR det H",
        "ICDAR e2e H",
        "ICDAR ms/img (median)",
        "IE Tower frames with a digit text",
        f"IE Tower frames as '{reference}'",
        "IE Tower ms/frame (median)",
        "rendered queries keeping a digit text",
        "of those showing a legible digit word",
        "rendered ms/query (median)",
    ]
    rendered = (
        f"every {args.synthetic_every}-th query of {args.synthetic}" if args.synthetic else "no rendered building"
    )
    table = markdown_table(header, rows) + (
        f"\n\nICDAR 2015 dev images 1-{args.icdar}, IE Tower dev {args.ie_tower} query frames (1280x720), "
        f"{rendered}; text stage "
        f"only, one thread; load average (1 min) at start and after each set: {', '.join(f'{v:.2f}' for v in loads)}."
        f"\n\nCommand: `{command()}`"
    )
    write(args.name, {"command": " ".join(sys.argv), "runs": runs, "load_average": loads}, table)


if __name__ == "__main__":
    main()
