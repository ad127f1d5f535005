"""What one reading adds to another: the digit texts that re-ranking would use, image by image, in two maps
of the same images (e.g. a cached map of the default and one of a reading setting).

    python benchmarks/text_diff.py MAP_A MAP_B [--name text_diff]
    python benchmarks/text_diff.py --smoke     # two maps of the smoke building, detector sides 160 and 320

A text counts when re-ranking would keep it from a query (confidence at least ``RerankConfig.min_text_score``,
a bare number ``bare_number_min_score``, normalised, through the digits filter). Per image of A that B
also holds: the texts B adds and drops; in all: how many of the added texts are one or two characters
long (a "1" or "-4" tells no floor).
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

from common import SMOKE_BUILDING, WORK, arguments, command, kept_digit_texts, markdown_table, write

from textinplace.mapstore import MapStore


def kept_texts(store: MapStore) -> dict[str, tuple[int, set[str]]]:
    """{image key: (floor, the digit texts re-ranking keeps)}."""
    return {record.key: (record.pose.floor, set(kept_digit_texts(record.texts))) for record in store.records()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("map_a", nargs="?")
    parser.add_argument("map_b", nargs="?")
    parser.add_argument("--name", default="text_diff")
    args = arguments(parser, map_a=str(WORK / "text-diff" / "det160"), map_b=str(WORK / "text-diff" / "det320"))
    if args.map_b is None:
        parser.error("two maps are required")
    if args.smoke:
        from textinplace.api import build_map
        from textinplace.config import ModelConfig

        for side, folder in ((160, args.map_a), (320, args.map_b)):
            if not Path(folder).is_dir():
                build_map(SMOKE_BUILDING / "database", folder, ModelConfig(det_side=side), progress=False)
    a, b = kept_texts(MapStore.open(args.map_a)), kept_texts(MapStore.open(args.map_b))
    rows, added, dropped = [], collections.Counter(), collections.Counter()
    for key, (floor, texts) in a.items():
        if key not in b or b[key][1] == texts:
            continue
        plus, minus = sorted(b[key][1] - texts), sorted(texts - b[key][1])
        added.update(plus)
        dropped.update(minus)
        rows.append([key, floor, ", ".join(sorted(texts)), ", ".join(plus), ", ".join(minus)])
    short = sum(n for t, n in added.items() if len(t) <= 2)
    summary = {
        "images_compared": sum(key in b for key in a),
        "images_changed": len(rows),
        "images_with_text_a": sum(bool(t) for _, t in a.values()),
        "images_with_text_b": sum(bool(b[k][1]) for k in a if k in b),
        "texts_added": sum(added.values()),
        "texts_added_of_one_or_two_characters": short,
        "texts_dropped": sum(dropped.values()),
    }
    table = markdown_table(["image", "floor", "texts in A", "added by B", "dropped by B"], rows) + (
        "\n\n"
        + ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in summary.items())
        + f"\n\nA: `{args.map_a}`, B: `{args.map_b}`"
        + f"\n\nCommand: `{command()}`"
    )
    write(args.name, {"command": " ".join(sys.argv), **summary, "added": dict(added), "dropped": dict(dropped)}, table)


if __name__ == "__main__":
    main()
