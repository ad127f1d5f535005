"""IE Tower dev (real multi-floor tower): Recall@1/5, VPR alone and re-ranked, both protocols.

    python benchmarks/ie_tower.py [--backbones effnet,ppocr] [--det-sides 960]

Imports ../shared/data/ie-tower-dev into runs/benchmarks/ie-tower (links), evaluates each backbone
and detector resolution once (maps are cached), then every re-ranking variant on the cached maps,
on the authors' split and with each query's own video excluded within +-5 frames.
"""

from __future__ import annotations

import argparse

from common import arguments, floor_vote, ie_tower_dataset, markdown_table, write

from textinplace.config import Config, ModelConfig, RerankConfig, StreamConfig
from textinplace.evaluation.run import evaluate

VARIANTS = [  # filters, score, floor evidence weight, one frame's floor vote (common.floor_vote)
    ("digits", "chars", 0.0, False),  # the paper (authors' code)
    ("digits", "paper", 0.0, False),
    ("digits", "fuzzy", 0.0, False),
    ("digits,idf", "chars", 0.0, False),
    ("digits,idf", "fuzzy", 0.0, False),
    ("digits", "chars", 0.5, False),
    ("digits,idf", "fuzzy", 0.5, False),
    ("digits,idf", "fuzzy", 1.0, False),
    ("digits", "chars", 0.5, True),  # the floor vote: won on the tune floors, lost on every held-out set
]


def loss_breakdown(result: dict) -> dict:
    """Where re-ranking cannot help or fails, counted over the queries VPR gets wrong at top-1."""
    wrong = [q for q in result["per_query"] if not q["vpr_correct"]]
    return {
        "vpr_wrong": len(wrong),
        "fixed": sum(q["rerank_correct"] for q in wrong),
        "no_text_read": sum(not q["query_texts"] for q in wrong),
        "text_not_matched": sum(
            bool(q["query_texts"]) and not q["matched_texts"] and not q["rerank_correct"] for q in wrong
        ),
        "matched_wrong_place": sum(bool(q["matched_texts"]) and not q["rerank_correct"] for q in wrong),
        "broken_by_rerank": sum(q["vpr_correct"] and not q["rerank_correct"] for q in result["per_query"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--backbones", default="effnet,ppocr")
    parser.add_argument("--det-sides", default="960")
    parser.add_argument("--checkpoint", default=None, help="a trained VPR head for the ppocr rows")
    parser.add_argument("--det-box-thresh", type=float, default=ModelConfig.det_box_thresh)
    parser.add_argument("--rec-min-score", type=float, default=ModelConfig.rec_min_score)
    parser.add_argument("--min-text-score", type=float, default=RerankConfig.min_text_score)
    parser.add_argument("--text-branch", default="off", help="off, adapter or bridge (issue 6)")
    parser.add_argument("--text-weights", default=None, help="the text branch's weights (textinplace train-text)")
    parser.add_argument("--det-coarse-side", type=int, default=0, help="coarse to fine reading (0: off)")
    parser.add_argument("--det-dilation", default="on" if ModelConfig.det_dilation else "off", choices=("on", "off"))
    parser.add_argument("--name", default="ie_tower", help="results/NAME.json and .md")
    args = arguments(parser, backbones="effnet", det_sides="320")
    dataset = ie_tower_dataset()
    rows, runs = [], []
    for backbone in args.backbones.split(","):
        for det_side in (int(v) for v in args.det_sides.split(",")):
            model = ModelConfig(
                backbone=backbone,
                det_side=det_side,
                det_box_thresh=args.det_box_thresh,
                rec_min_score=args.rec_min_score,
                checkpoint=args.checkpoint if backbone == "ppocr" else None,
                text_branch=args.text_branch,
                text_weights=args.text_weights,
                det_coarse_side=args.det_coarse_side,
                det_dilation=args.det_dilation == "on",
            )
            for filters, score, floor_weight, vote in VARIANTS:
                rerank = RerankConfig(
                    filters=tuple(filters.split(",")),
                    score=score,
                    floor_weight=floor_weight,
                    min_text_score=args.min_text_score,
                )
                label = backbone + (" (trained)" if model.checkpoint else "")
                label += f" + text {args.text_branch}" if args.text_branch != "off" else ""
                row = [label, det_side, filters, score, floor_weight, "on" if vote else "off"]
                run = {
                    "model": model.__dict__,
                    "rerank": {"filters": filters, "score": score, "floor_weight": floor_weight, "floor_vote": vote},
                }
                config = Config(model, rerank, floor_vote() if vote else StreamConfig())
                for protocol, exclude in (("split", None), ("window5", dataset / "exclude_window5.csv")):
                    result = evaluate(dataset, config, recall_values=(1, 5), exclude=exclude, progress=False)
                    overall = result["results"]["all"]
                    row += [overall["vpr"]["R@1"], overall["rerank"]["R@1"], overall["rerank"]["R@5"]]
                    run[protocol] = {
                        "results": result["results"],
                        "latency_ms": result["latency_ms"],
                        "queries_with_text": result["queries_with_text"],
                        "losses": loss_breakdown(result),
                    }
                rows.append(row)
                runs.append(run)
                print(row, flush=True)
    header = [
        "backbone",
        "det side",
        "filters",
        "score",
        "floor w",
        "floor vote",
        "split VPR R@1",
        "split re-ranked R@1",
        "split re-ranked R@5",
        "window VPR R@1",
        "window re-ranked R@1",
        "window re-ranked R@5",
    ]
    write(args.name, {"runs": runs}, markdown_table(header, rows))


if __name__ == "__main__":
    main()
