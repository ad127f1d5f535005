"""A self-contained HTML report of an evaluation: the recall table, a Recall@K plot, and for a sample
of queries a figure like the paper's Fig. 7 (the query, the top-1 before and after re-ranking with
green or red borders, and the discriminative texts under each image)."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

from PIL import Image, ImageOps

from textinplace.evaluation.recall import METHODS
from textinplace.images import load_image

GREEN, RED = (40, 170, 60), (210, 40, 40)


def _png_data_uri(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def recall_plot(result: dict) -> str:
    """Recall@K for VPR alone and re-ranked, all floors: a PNG data URI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    overall = result["results"]["all"]
    ks = [int(name[2:]) for name in overall["vpr"]]
    figure, axis = plt.subplots(figsize=(5, 3.2))
    axis.plot(ks, [overall["vpr"][f"R@{k}"] for k in ks], "o-", label="VPR alone")
    axis.plot(ks, [overall["rerank"][f"R@{k}"] for k in ks], "s-", label="re-ranked by text")
    axis.set_xscale("log")
    axis.minorticks_off()
    axis.set_xticks(ks, [str(k) for k in ks])
    axis.set_xlabel("K")
    axis.set_ylabel("Recall@K (%)")
    axis.set_ylim(0, 100)
    axis.grid(alpha=0.3)
    axis.legend()
    uri = _png_data_uri(figure)
    plt.close(figure)
    return uri


def posterior_plot(query: dict, floors: list[int]) -> str:
    """A stream's floor posterior after each of its frames and the query (stacked areas): a PNG data URI."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    posteriors = np.array(query["stream_posteriors"]).T  # (F, frames + 1)
    steps = np.arange(posteriors.shape[1])
    figure, axis = plt.subplots(figsize=(4.2, 2.4))
    axis.stackplot(steps, posteriors, labels=[f"floor {f}" for f in floors])
    axis.set_xticks(steps, [f"-{len(steps) - 1 - i}" if i < len(steps) - 1 else "query" for i in steps])
    axis.set_ylim(0, 1)
    axis.set_ylabel("P(floor)")
    axis.set_title(f"true floor {query['floor']}", fontsize=9)
    axis.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5))
    uri = _png_data_uri(figure)
    plt.close(figure)
    return uri


def stream_section(result: dict, root: Path, count: int = 4) -> str:
    """The streams a fused answer got right and one frame got wrong (then others): the query, the two
    answers and the floor posterior over the stream's frames."""
    with_stream = [q for q in result["per_query"] if q.get("stream_posteriors")]
    fixed = [q for q in with_stream if q["stream_correct"] and not q["rerank_correct"]]
    rest = [q for q in with_stream if q not in fixed]
    rows = []
    for query in (fixed + rest)[:count]:
        carried = [t for s in query["stream_support"] for t in s["texts"]]
        rows.append(
            "<tr>"
            + _query_cell(root, query)
            + _answer_cell(root, query, "rerank", "one frame", query["rerank_top1_texts"])
            + _answer_cell(root, query, "stream", "stream", carried)
            + f'<td><img alt="floor posterior" src="{posterior_plot(query, result["floors"])}"></td>'
            + "</tr>"
        )
    calibration = "".join(
        f"<tr><td>{html.escape(method)}</td><td>{point['threshold']}</td><td>{point['answered']}</td>"
        f"<td>{point['precision']}</td><td>{point['recall']}</td></tr>"
        for method, values in result["calibration"].items()
        for point in values["curve"]
    )
    return f"""<h2>Streams</h2>
<p>Each query answered after the frames before it: one frame's answer, the stream's (the texts carried from
earlier frames under it) and the floor belief over the stream's frames.</p>
<table class="fig" id="streams">{"".join(rows)}</table>
<h3>Confidence</h3>
<table id="calibration"><tr><th>answers</th><th>confidence &ge;</th><th>answered</th><th>precision (%)</th>
<th>recall (%)</th></tr>{calibration}</table>"""


def thumbnail(path: Path, colour: tuple[int, int, int] | None, width: int = 260) -> str:
    """An image scaled to ``width`` with a coloured border: a JPEG data URI."""
    image = Image.fromarray(load_image(path))
    image.thumbnail((width, width))
    if colour is not None:
        image = ImageOps.expand(image, border=6, fill=colour)
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=85)
    return "data:image/jpeg;base64," + base64.b64encode(buffer.getvalue()).decode()


def pick_examples(per_query: list[dict], count: int) -> list[dict]:
    """Queries whose top-1 re-ranking fixed first, then ones it broke, then remaining failures."""
    fixed = [q for q in per_query if q["rerank_correct"] and not q["vpr_correct"]]
    broken = [q for q in per_query if q["vpr_correct"] and not q["rerank_correct"]]
    failed = [q for q in per_query if not q["vpr_correct"] and not q["rerank_correct"]]
    kept = [q for q in per_query if q["vpr_correct"] and q["rerank_correct"]]
    ordered = fixed[: count // 2] + broken[: count // 4] + failed[: count // 4] + fixed + failed + broken + kept
    picked: dict[str, dict] = {}
    for query in ordered:
        picked.setdefault(query["query"], query)
    return list(picked.values())[:count]


def _cell(uri: str, title: str, texts: list[str]) -> str:
    caption = html.escape(", ".join(texts) or "no discriminative text")
    return f'<td><div class="t">{html.escape(title)}</div><img src="{uri}"><div class="x">{caption}</div></td>'


def _query_cell(root: Path, query: dict) -> str:
    return _cell(
        thumbnail(root / "queries" / query["query"], None), f"query (floor {query['floor']})", query["query_texts"]
    )


def _answer_cell(root: Path, query: dict, method: str, title: str, texts: list[str]) -> str:
    """The top-1 database image of ``method`` (``vpr``, ``rerank``, ``stream``), green when correct, red when not."""
    colour = GREEN if query[f"{method}_correct"] else RED
    return _cell(thumbnail(root / "database" / query[f"{method}_top1"], colour), title, texts)


def write_report(result: dict, path: str | Path, examples: int = 8) -> Path:
    """Write the report of :func:`textinplace.evaluation.run.evaluate`'s result to ``path``."""
    root = Path(result["dataset"])
    names = list(result["results"]["all"]["vpr"])
    methods = [m for m in METHODS if m in result["results"]["all"]]
    header = "".join(f"<th>{METHODS[m]} {n}</th>" for m in methods for n in names)
    rows = []
    for group, values in result["results"].items():
        cells = [f"{values[m][n]:.1f}" for m in methods for n in names]
        rows.append(
            f"<tr><td>{html.escape(group)}</td><td>{values['num_queries']}</td>"
            + "".join(f"<td>{c}</td>" for c in cells)
            + "</tr>"
        )
    latency = "".join(f"<td>{v:.1f}</td>" for v in result["latency_ms"].values())
    figures = []
    for query in pick_examples(result["per_query"], examples):
        figures.append(
            "<tr>"
            + _query_cell(root, query)
            + _answer_cell(root, query, "vpr", "VPR top-1", query["vpr_top1_texts"])
            + _answer_cell(root, query, "rerank", "re-ranked top-1", query["rerank_top1_texts"])
            + "</tr>"
        )
    config = result["config"]
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>textinplace evaluation</title>
<style>
body {{ font-family: sans-serif; margin: 24px; color: #222; }}
table {{ border-collapse: collapse; margin: 12px 0; }}
td, th {{ border: 1px solid #ccc; padding: 4px 8px; text-align: right; }}
table.fig td {{ border: none; text-align: center; vertical-align: top; }}
.t {{ font-weight: bold; }} .x {{ font-family: monospace; max-width: 270px; }}
</style></head><body>
<h1>TextInPlace evaluation</h1>
<p id="summary">{html.escape(str(root))}: {result["num_queries"]} queries, {result["num_database"]} database images;
backbone <b>{config["model"]["backbone"]}</b>, aggregator {config["model"]["aggregator"]},
filters {", ".join(config["rerank"]["filters"])}, score {config["rerank"]["score"]}, K = {config["rerank"]["top_k"]};
positives on the same floor within {result["threshold_m"]} m.</p>
<h2>Recall (%)</h2>
<table id="recall"><tr><th>floor</th><th>queries</th>{header}</tr>{"".join(rows)}</table>
<h2>Latency per query (ms)</h2>
<table id="latency"><tr>{"".join(f"<th>{k}</th>" for k in result["latency_ms"])}</tr><tr>{latency}</tr></table>
<img id="recall-plot" alt="Recall@K" src="{recall_plot(result)}">
<h2>Examples</h2>
<p>Green border: a correct place (same floor, within the threshold); red: wrong.</p>
<table class="fig" id="examples">{"".join(figures)}</table>
{stream_section(result, root) if result.get("stream") else ""}
</body></html>
"""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path
