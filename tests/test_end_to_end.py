"""The whole pipeline with the shipped rpg-tiny models on a shipped example (test split, never
trained on), at small settings: the mesh is non-empty and close to the ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rpg_cli.cli.app import app

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
OBJECTS = ("car_200003", "chair_200001", "lamp_200004", "vase_200002")


@pytest.fixture(scope="module")
def metrics(tmp_path_factory) -> dict[str, dict]:
    """Reconstruct every shipped example at test settings (10 steps, octree 64) and evaluate it."""
    out_dir = tmp_path_factory.mktemp("e2e")
    result = {}
    for name in OBJECTS:
        rc = EXAMPLES / name / "render_cond"
        out = out_dir / f"{name}.glb"
        res = CliRunner().invoke(app, ["reconstruct", str(rc), "-o", str(out), "--steps", "10",
                                       "--octree-resolution", "64", "--json"])
        assert res.exit_code == 0, res.output
        summary = json.loads(res.stdout)
        assert summary["stages"][0]["stage"] == "segment" and summary["params"]["view_ids"] == [9, 18, 19, 20]
        assert summary["params"]["init"] == "interp" and summary["params"]["points_from"] == "point_head"
        ev = CliRunner().invoke(app, ["eval", str(out), str(rc / "mesh.ply"), "--samples", "20000", "--json"])
        assert ev.exit_code == 0, ev.output
        result[name] = json.loads(ev.stdout)
    return result


def test_reconstructions_are_close_to_the_ground_truth(metrics):
    # rpg-tiny (CPU-trained) at these settings, default `interp` with the checkpoint's `rpg.mask_refine: hull`
    # (cameras from the silhouettes, the network's depth placed inside the visual hull) and the solid clipped
    # to that hull (`--hull-clip`): F@0.1 car 0.90, chair 0.71, lamp 0.83, vase 0.99 (mean 0.85, CD 0.057;
    # unclipped, `--no-hull-clip`: car 0.91, chair 0.68, lamp 0.66, vase 0.94, mean 0.80, CD 0.064; before the
    # orbit search ranked its survivors by coherence, solver version 3: mean 0.76, CD 0.076). With
    # `--mask-refine none` (its point map): car 0.87, chair 0.51, lamp 0.67, vase 0.98 (mean 0.76, CD 0.083).
    # Those were v1's DiT. With the DiT fine-tuned on the shape world (`checkpoints/dit_v1-world`, v1's VAE kept):
    # car 0.92, chair 0.93, lamp 0.86, vase 0.93 (mean 0.91, CD 0.047; `python tools/bench_e2e.py`), hence the bars.
    # The shipped v2-xs pair (its own VAE and DiT, trained on the shape world; DiT EMA at 35,298 steps): car 0.90,
    # chair 0.83, lamp 0.89, vase 0.98 (mean 0.898, CD 0.047); over seeds 0 / 3 / 6 mean F 0.849 against the old
    # pair's 0.812 (`python tools/bench_e2e.py --seeds 0,3,6`). Hence mean F 0.87 -> 0.88 and CD 0.054 -> 0.053; the
    # minimum stays 0.80: one object swings most with its sample (the chair 0.83 / 0.38 / 0.79 at seeds 0 / 3 / 6).
    # Its schedule completed (EMA at 37,000 steps, shipped): mean F 0.899, min F 0.832, CD 0.0469 at seed 0 (0.851 /
    # 0.663 / 0.0599 over seeds 0 / 3 / 6): too close to the last to move the bars.
    # The pair trained in vae_xs-world's latent space (DiT EMA at 16,000 steps, guidance 2): car 0.835, chair 0.917,
    # lamp 0.958, vase 0.994 (mean 0.926, min 0.835, CD 0.041 at seed 0; over seeds 0 / 3 / 6
    # 0.908 / 0.832 / 0.0459, lowest seed mean 0.884, lowest minimum 0.800). Hence mean F 0.88 -> 0.90 and CD 0.053 ->
    # 0.048; the minimum stays 0.80.
    # Silhouette cameras searched on masks cut 4x finer (solver version 5): car 0.887, chair 0.912, lamp 0.975, vase
    # 0.994 (mean 0.942, min 0.887, CD 0.039 at seed 0; over seeds 0 / 3 / 6 0.907 / 0.836 / 0.0447, seed means
    # 0.942 / 0.909 / 0.870, lowest minimum 0.785). Hence mean F 0.90 -> 0.91 and CD 0.048 -> 0.046; the minimum stays.
    # Six candidates instead of three (`rpg.candidates: 6`; seeds S ... S + 5, a superset of the three): car 0.887,
    # chair 0.916, lamp 0.971, vase 0.997 (mean 0.943, min 0.887, CD 0.0389 at seed 0; over seeds 0 / 6 / 12
    # `python tools/bench_e2e.py --seeds 0,6,12` 0.931 / 0.865 / 0.0399 against three's 0.909 / 0.836 / 0.0438,
    # seed means 0.943 / 0.931 / 0.919, lowest minimum 0.850). Hence mean F 0.91 -> 0.92, min F 0.80 -> 0.82 and
    # CD 0.046 -> 0.044.
    # The silhouette fit of the chosen sample (`rpg.silhouette_fit_steps: 30`): car 0.914, chair 0.971, lamp 0.951,
    # vase 0.997 (mean 0.958, min 0.914, CD 0.0369 at seed 0; over seeds 0 / 6 / 12 0.952 / 0.898 / 0.0367, seed
    # means 0.958 / 0.947 / 0.951, lowest minimum 0.874). Hence mean F 0.92 -> 0.94, min F 0.82 -> 0.86 and CD 0.044
    # -> 0.040.
    # A blob or a mis-wired stage (e.g. guidance 5, cameras in the wrong frame) scores F ≈ 0.3-0.5.
    f = {k: m["fscore"] for k, m in metrics.items()}
    cd = {k: m["chamfer_l1"] for k, m in metrics.items()}
    assert sum(f.values()) / len(f) >= 0.94, f
    assert min(f.values()) >= 0.86, f
    assert sum(cd.values()) / len(cd) < 0.040, cd
