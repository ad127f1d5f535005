"""VPR-Bench corridor (Milford 2013): little readable text, mild repetition. Re-ranking must not hurt.

python benchmarks/corridor.py [--backbones effnet,ppocr]
"""

from __future__ import annotations

import argparse

from common import DATA, WORK, arguments, markdown_table, require, write

from textinplace.config import Config, ModelConfig, RerankConfig
from textinplace.datasets.importers import import_vpr_bench
from textinplace.evaluation.run import evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--backbones", default="effnet,ppocr")
    args = arguments(parser, backbones="effnet")
    source = require(DATA / "vpr-bench-corridor")
    dataset = WORK / "corridor"
    if not (dataset / "queries").is_dir():
        import_vpr_bench(source, dataset)
    rows, runs = [], []
    for backbone in args.backbones.split(","):
        for filters, score, floor_weight in (("digits", "chars", 0.0), ("digits,idf", "fuzzy", 0.5)):
            rerank = RerankConfig(filters=tuple(filters.split(",")), score=score, floor_weight=floor_weight)
            result = evaluate(
                dataset, Config(ModelConfig(backbone=backbone), rerank), recall_values=(1, 5), progress=False
            )
            overall = result["results"]["all"]
            runs.append(
                {
                    "backbone": backbone,
                    "filters": filters,
                    "score": score,
                    "floor_weight": floor_weight,
                    "results": result["results"],
                    "queries_with_text": result["queries_with_text"],
                }
            )
            rows.append(
                [
                    backbone,
                    filters,
                    score,
                    floor_weight,
                    overall["vpr"]["R@1"],
                    overall["rerank"]["R@1"],
                    overall["vpr"]["R@5"],
                    overall["rerank"]["R@5"],
                    result["queries_with_text"],
                ]
            )
            print(rows[-1], flush=True)
    header = [
        "backbone",
        "filters",
        "score",
        "floor w",
        "VPR R@1",
        "re-ranked R@1",
        "VPR R@5",
        "re-ranked R@5",
        "queries with text",
    ]
    write("corridor", {"runs": runs}, markdown_table(header, rows))


if __name__ == "__main__":
    main()
