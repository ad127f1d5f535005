"""benchmarks/scale.py end to end on its tiny generated data (--smoke): build, search, remove 1 %, compact
and rebuild, in seconds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_scale_smoke_measures_search_and_removal(tmp_path):
    out = tmp_path / "ivfpq.json"
    env = {**os.environ, "TEXTINPLACE_WORK": str(tmp_path), "TEXTINPLACE_THREADS": "1"}
    command = [sys.executable, "benchmarks/scale.py", "--smoke", "--index", "ivfpq", "--json", str(out)]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]  # a removed image found by a search fails the run
    result = json.loads(out.read_text())
    assert (result["size"], result["queries"], result["index"]) == (2000, 40, "ivfpq")
    removal = result["removal"]
    assert removal["removed"] == 20 and removal["remove_s"] >= 0 and removal["compact_s"] >= 0
    for name in ("skipping", "compacted", "rebuilt", "flat_kept"):
        assert set(removal[f"recall_{name}"]) == {"vpr", "rerank"}
    assert 0 <= removal["top100_overlap_with_rebuilt"]["skipping"] <= 1
    assert not (tmp_path / "scale-smoke" / "2000" / "ivfpq-removal").exists()  # the copies are not kept
