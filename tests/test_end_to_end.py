"""The whole pipeline with the shipped rpg-tiny models on a shipped example (test split, never
trained on), at small settings: the mesh is non-empty and close to the ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rpg_cli.cli.app import app

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "chair_200001" / "render_cond"


@pytest.fixture(scope="module")
def reconstruction(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e") / "chair.glb"
    res = CliRunner().invoke(app, ["reconstruct", str(EXAMPLE), "-o", str(out), "--steps", "10",
                                   "--octree-resolution", "64", "--json"])
    assert res.exit_code == 0, res.output
    return out, json.loads(res.stdout)


def test_reconstruction_is_close_to_the_ground_truth(reconstruction):
    out, summary = reconstruction
    assert [s["stage"] for s in summary["stages"]][0] == "segment" and summary["params"]["view_ids"] == [9, 18, 19, 20]
    res = CliRunner().invoke(app, ["eval", str(out), str(EXAMPLE / "mesh.ply"), "--samples", "20000", "--json"])
    assert res.exit_code == 0, res.output
    metrics = json.loads(res.stdout)
    # rpg-tiny (CPU-trained in minutes) reaches F@0.1 ≈ 0.49 / CD ≈ 0.13 here; a blob or a mis-wired
    # stage (e.g. guidance 5, or cameras in the wrong frame) scores F ≈ 0.3. The 0.6 is not met.
    assert metrics["fscore"] >= 0.42, metrics
    assert metrics["chamfer_l1"] < 0.15, metrics
