"""tools/compare_bench.py: paired F differences between two bench runs."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import TOOLS, load_tool

CB = load_tool("compare_bench")


def _rows(folder, scores):
    folder.mkdir()
    lines = [json.dumps({"object": o, "configuration": "random", "fscore": f, "chamfer_l1": c, "error": None})
             for o, (f, c) in scores.items()]
    (folder / "rows.jsonl").write_text("\n".join(lines) + "\n")
    return str(folder)


def test_pairs_by_object_joins_shards_and_counts_better_and_worse(tmp_path):
    a1 = _rows(tmp_path / "a1", {"box_1": (0.5, 0.10), "box_2": (0.7, 0.08)})
    a2 = _rows(tmp_path / "a2", {"cone_3": (0.9, 0.05), "only_in_a_4": (0.1, 0.3)})
    b = _rows(tmp_path / "b", {"box_1": (0.8, 0.06), "box_2": (0.7, 0.08), "cone_3": (0.8, 0.06)})
    res = CB.compare(CB.read_rows(f"{a1},{a2}"), CB.read_rows(b))
    assert res["pairs"] == 3  # the object only A scored is left out
    assert res["a"]["fscore"] == pytest.approx(0.7) and res["b"]["fscore"] == pytest.approx(0.7667, abs=1e-4)
    assert res["df_mean"] == pytest.approx(0.2 / 3)
    d = [0.3, 0.0, -0.1]  # standard error of the mean difference
    m = sum(d) / 3
    assert res["df_se"] == pytest.approx((sum((x - m) ** 2 for x in d) / 2 / 3) ** 0.5)
    assert (res["better"], res["worse"]) == (1, 1)
    assert res["families"] == {"cone": pytest.approx(-0.1), "box": pytest.approx(0.15)}


def test_a_missing_folder_is_a_one_line_error(tmp_path):
    out = subprocess.run([sys.executable, str(TOOLS / "compare_bench.py"), str(tmp_path / "nope"), str(tmp_path)],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "rows.jsonl: no such file" in out.stderr and "Traceback" not in out.stderr
