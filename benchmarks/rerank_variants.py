"""Re-ranking variants on an already evaluated dataset (its maps are cached, so only re-ranking runs).

python benchmarks/rerank_variants.py runs/demo/building-demo-0 --cache runs/demo/maps --name demo_variants
"""

from __future__ import annotations

import argparse

from common import SMOKE_BUILDING, arguments, markdown_table, write

from textinplace.config import Config, ModelConfig, RerankConfig
from textinplace.evaluation.run import evaluate

VARIANTS = [
    ("digits", "chars", 0.0),
    ("digits", "fuzzy", 0.0),
    ("digits,idf", "chars", 0.0),
    ("digits,idf", "fuzzy", 0.0),
    ("digits", "chars", 0.5),
    ("digits,idf", "fuzzy", 0.5),
    ("idf", "fuzzy", 0.5),
]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset", nargs="?")
    parser.add_argument("--cache", default=None)
    parser.add_argument("--backbone", default=ModelConfig.backbone)
    parser.add_argument("--exclude", default=None)
    parser.add_argument("--name", default="rerank_variants")
    args = arguments(parser, dataset=str(SMOKE_BUILDING))
    if args.dataset is None:
        parser.error("the dataset (an evaluation-layout folder) is required")
    rows, runs = [], []
    for filters, score, floor_weight in VARIANTS:
        rerank = RerankConfig(filters=tuple(filters.split(",")), score=score, floor_weight=floor_weight)
        result = evaluate(
            args.dataset,
            Config(ModelConfig(backbone=args.backbone), rerank),
            recall_values=(1, 5),
            exclude=args.exclude,
            cache_dir=args.cache,
            progress=False,
        )
        overall = result["results"]["all"]
        runs.append({"filters": filters, "score": score, "floor_weight": floor_weight, "results": result["results"]})
        rows.append(
            [
                filters,
                score,
                floor_weight,
                overall["vpr"]["R@1"],
                overall["rerank"]["R@1"],
                overall["rerank"]["R@5"],
                result["queries_with_text"],
            ]
        )
    header = ["filters", "score", "floor w", "VPR R@1", "re-ranked R@1", "re-ranked R@5", "queries with text"]
    write(args.name, {"dataset": args.dataset, "runs": runs}, markdown_table(header, rows))


if __name__ == "__main__":
    main()
