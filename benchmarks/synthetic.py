"""The synthetic Maze-with-Text building: Recall@1/5/10 per floor, VPR alone and re-ranked (like the
paper's Table II), an ablation over the re-ranking parts (like Table IV), and rendering throughput.
The ablation also counts the queries that keep a text after the filters, against the queries whose
rendered ground truth shows a legible word with a digit (what the reading could keep at best).

    python benchmarks/synthetic.py [--preset full] [--seed 0] [--backbones effnet,ppocr] [--det-side 960]
                                   [--checkpoints PATH_OR_NAME ...] [--name NAME]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from common import WORK, arguments, digit_texts_in_view, floor_vote, markdown_table, synth_preset, write

from textinplace.config import Config, ModelConfig, RerankConfig, StreamConfig
from textinplace.demo import ensure_building
from textinplace.evaluation.run import evaluate

ABLATION = [  # the last one is the default configuration
    ("paper: digits + chars", RerankConfig(filters=("digits",), score="chars", floor_weight=0.0), StreamConfig()),
    ("+ fuzzy score", RerankConfig(filters=("digits",), score="fuzzy", floor_weight=0.0), StreamConfig()),
    ("+ idf filter", RerankConfig(filters=("digits", "idf"), score="fuzzy", floor_weight=0.0), StreamConfig()),
    ("+ floor evidence", RerankConfig(filters=("digits", "idf"), score="fuzzy", floor_weight=0.5), StreamConfig()),
    ("+ one frame's floor vote (first_frame_belief)", RerankConfig(), floor_vote()),
    ("defaults: digits + chars + floor evidence", RerankConfig(), StreamConfig()),
]


def head_label(checkpoint: str) -> str:
    """A shipped name as it is; a training run's ``DIR/best.pt`` as DIR."""
    path = Path(checkpoint)
    return path.parent.name if path.suffix == ".pt" else checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--preset", default="full")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backbones", default="effnet,ppocr")
    parser.add_argument("--det-side", type=int, default=ModelConfig().det_side, help="the text detector's input side")
    parser.add_argument("--checkpoints", nargs="*", default=[], help="trained VPR heads (files or shipped names)")
    parser.add_argument("--name", help="results/NAME.{json,md} (default synthetic_PRESET[_detSIDE])")
    args = arguments(parser, preset="smoke", backbones="effnet")
    building = WORK / f"building-{args.preset}-{args.seed}"
    start = time.perf_counter()
    fresh = not (building / "meta.json").is_file()
    ensure_building(building, synth_preset(args.preset), args.seed)
    render_s = time.perf_counter() - start if fresh else None
    meta = json.loads((building / "meta.json").read_text())
    per_floor_rows, ablation_rows, runs = [], [], []
    models = [ModelConfig(backbone=b, det_side=args.det_side) for b in args.backbones.split(",")]
    for checkpoint in args.checkpoints:
        import torch

        from textinplace.vpr.checkpoint import resolve_checkpoint

        card = torch.load(resolve_checkpoint(checkpoint), map_location="cpu", weights_only=True)
        models.append(
            ModelConfig(
                backbone=card["backbone"], aggregator=card["aggregator"], checkpoint=checkpoint, det_side=args.det_side
            )
        )
    for model in models:
        label = model.backbone + (f" + {head_label(model.checkpoint)}" if model.checkpoint else "")
        for name, rerank, stream in ABLATION:
            result = evaluate(building, Config(model, rerank, stream), recall_values=(1, 5, 10), progress=False)
            runs.append(
                {
                    "model": label,
                    "variant": name,
                    "results": result["results"],
                    "latency_ms": result["latency_ms"],
                    "queries_with_text": result["queries_with_text"],
                }
                | digit_texts_in_view(building, result["per_query"])
            )
            overall = result["results"]["all"]
            ablation_rows.append(
                [
                    label,
                    name,
                    overall["vpr"]["R@1"],
                    overall["rerank"]["R@1"],
                    overall["rerank"]["R@5"],
                    overall["rerank"]["R@10"],
                    result["queries_with_text"],
                    f"{runs[-1]['of_them_keeping_text']} of {runs[-1]['queries_with_digit_in_view']}",
                    f"{runs[-1]['median_px_keeping']} / {runs[-1]['median_px_not_keeping']}",
                ]
            )
            if name == ABLATION[0][0] or name == ABLATION[-1][0]:
                for group, values in result["results"].items():
                    per_floor_rows.append(
                        [label, name, group, values["num_queries"]]
                        + [values["vpr"][k] for k in ("R@1", "R@5", "R@10")]
                        + [values["rerank"][k] for k in ("R@1", "R@5", "R@10")]
                    )
            print(ablation_rows[-1], flush=True)
    table = (
        f"Building `{args.preset}` seed {args.seed}: {meta.get('counts', {}).get('total', '')}; "
        f"detector side {args.det_side}"
        + (f"; rendered in {render_s:.0f} s" if render_s else "")
        + "\n\n"
        + markdown_table(
            [
                "model",
                "re-ranking",
                "floor",
                "queries",
                "VPR R@1",
                "VPR R@5",
                "VPR R@10",
                "re-ranked R@1",
                "re-ranked R@5",
                "re-ranked R@10",
            ],
            per_floor_rows,
        )
        + "\n\nAblation (all floors):\n\n"
        + markdown_table(
            [
                "model",
                "re-ranking",
                "VPR R@1",
                "re-ranked R@1",
                "re-ranked R@5",
                "re-ranked R@10",
                "queries keeping a text",
                "of the queries showing a legible digit text",
                "their tallest digit word, median px: keeping / not",
            ],
            ablation_rows,
        )
    )
    side = "" if args.det_side == ModelConfig().det_side else f"_det{args.det_side}"
    write(
        args.name or f"synthetic_{args.preset}{side}",
        {"preset": args.preset, "seed": args.seed, "det_side": args.det_side, "render_s": render_s, "runs": runs},
        table,
    )


if __name__ == "__main__":
    main()
