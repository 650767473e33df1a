"""The pipeline over the stage cache, with small random-weight models in the official layouts:
what is recomputed when, `--until`, and identical bytes across cold runs."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from rpg_cli.cli.app import app
from rpg_cli.pipeline import STAGE_NAMES, RunParams, run_pipeline

from conftest import REAL

OBJ = REAL / "1b81d3db" / "render_cond"
VIEWS = (9, 18)


@pytest.fixture(scope="module")
def base(random_models) -> RunParams:
    shape, recon = random_models
    return RunParams(
        images=tuple(str(OBJ / f"{i:03d}.png") for i in VIEWS),
        view_ids=VIEWS,
        weights=str(shape),
        recon_weights=str(recon),
        steps=2,
        octree_resolution=32,
    )


def computed(result) -> list[str]:
    return [r.stage for r in result.records if not r.cached]


def test_stage_order_is_the_method():
    assert STAGE_NAMES == ("segment", "reconstruct", "select", "encode", "invert", "modulate", "denoise", "extract")


def test_rerun_and_parameter_ownership(base, tmp_path):
    wd = tmp_path / "w"
    first = run_pipeline(base, wd)
    assert computed(first) == list(STAGE_NAMES)
    nfe = {r.stage: r.nfe for r in first.records}
    assert nfe["invert"] == 2 * 2  # order 2 × 2 steps, guidance 1
    assert nfe["denoise"] == 2 * 2 * 2  # twice that with classifier-free guidance
    assert computed(run_pipeline(base, wd)) == []
    # the seed, c_min and the mapping belong to modulate: the inversion is never redone
    for change in ({"seed": 1}, {"c_min": 0.3}, {"mapping": "sigmoid"}):
        assert computed(run_pipeline(replace(base, **change), wd)) == ["modulate", "denoise", "extract"], change
    assert computed(run_pipeline(replace(base, octree_resolution=40), wd)) == ["extract"]
    assert computed(run_pipeline(replace(base, guidance=3.0), wd)) == ["denoise", "extract"]
    # every configuration kept its own artifacts: going back computes nothing
    assert computed(run_pipeline(replace(base, seed=1), wd)) == []
    # --force recomputes from a stage on
    assert computed(run_pipeline(base, wd, force="invert")) == ["invert", "modulate", "denoise", "extract"]


def test_until_stops_and_random_init_skips_inversion(base, tmp_path):
    res = run_pipeline(base, tmp_path / "u", until="encode")
    assert [r.stage for r in res.records] == ["segment", "reconstruct", "select", "encode"]
    assert not list((tmp_path / "u").glob("*_invert.*.npz"))
    res = run_pipeline(replace(base, init="random"), tmp_path / "u", until="modulate")
    assert [r.stage for r in res.records] == ["segment", "reconstruct", "modulate"]
    assert computed(res) == ["modulate"]


def test_modulated_noise_follows_the_table(base, tmp_path):
    wd = tmp_path / "m"
    inv = run_pipeline(replace(base, init="interp"), wd, until="modulate").artifacts
    T = inv["modulate"]["z_noise"].shape[0]
    Q = inv["invert"]["z_inv"].shape[0]
    assert Q == T // 2 and list(inv["modulate"]["token_split"]) == [Q, T - Q]
    pad = run_pipeline(replace(base, init="pad"), wd, until="modulate")
    assert computed(pad) == ["modulate"]  # pad shares encode + inversion with interp
    z_pad = pad.artifacts["modulate"]["z_noise"]
    np.testing.assert_array_equal(z_pad[:Q], inv["invert"]["z_inv"])
    np.testing.assert_array_equal(z_pad[Q:], inv["modulate"]["z_noise"][Q:])  # same random draw R
    full = run_pipeline(replace(base, init="inv"), wd, until="modulate")
    assert "select" in computed(full) and full.artifacts["invert"]["z_inv"].shape[0] == T


def test_two_cold_runs_give_identical_bytes(base, tmp_path):
    runner = CliRunner()
    outs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.ply"
        args = [
            "reconstruct", str(OBJ), "-o", str(out), "--views", "9,18", "--steps", "2", "--octree-resolution", "32",
            "--weights", base.weights, "--recon-weights", base.recon_weights, "-q",
        ]
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] and len(outs[0]) > 100


def test_status_reports_a_run(base, tmp_path):
    wd = tmp_path / "s"
    run_pipeline(base, wd, until="select")
    res = CliRunner().invoke(app, ["status", str(wd), "--json"])
    assert res.exit_code == 0, res.output
    import json

    doc = json.loads(res.stdout)
    assert [s["stage"] for s in doc["stages"]] == ["segment", "reconstruct", "select"]
    assert {s["state"] for s in doc["stages"]} == {"done"}


def test_points_source_follows_the_recon_checkpoint(base, random_models, tmp_path):
    """`points_from` left unset takes the reconstruction config's `rpg.points_from` (depth when absent):
    the point-head default gives the same artifact as asking for it, and other points than depth."""
    import json
    import shutil

    _, recon = random_models
    ph = tmp_path / "recon_point_head"
    shutil.copytree(recon, ph)
    cfg = json.loads((ph / "config.json").read_text())
    cfg["rpg"]["points_from"] = "point_head"
    (ph / "config.json").write_text(json.dumps(cfg))
    wd = tmp_path / "w"
    by_default = run_pipeline(replace(base, recon_weights=str(ph)), wd, until="reconstruct")
    assert by_default.params.points_from == "point_head"
    asked = run_pipeline(replace(base, recon_weights=str(ph), points_from="point_head"), wd, until="reconstruct")
    assert computed(asked) == []
    depth = run_pipeline(replace(base, recon_weights=str(ph), points_from="depth"), wd, until="reconstruct")
    assert computed(depth) == ["reconstruct"]
    a, b = by_default.artifacts["reconstruct"], depth.artifacts["reconstruct"]
    assert not np.allclose(np.asarray(a["points"])[:100], np.asarray(b["points"])[:100])
    assert run_pipeline(base, tmp_path / "w2", until="reconstruct").params.points_from == "depth"
    cfg["rpg"]["points_from"] = "voxels"
    (ph / "config.json").write_text(json.dumps(cfg))
    from rpg_cli.errors import RpgError
    from rpg_cli.stages.model_configs import read_recon_config

    read_recon_config.cache_clear()
    with pytest.raises(RpgError, match="points_from"):
        run_pipeline(replace(base, recon_weights=str(ph)), tmp_path / "w3", until="reconstruct")


# -- the colouring step after extract ---------------------------------------------------------------
def colour_records(result) -> list[tuple[str, bool]]:
    return [(r.stage, r.cached) for r in result.output_records]


def test_colour_step_is_cached_after_extract(base, tmp_path):
    """Colouring follows extract as an output step: keyed by extract, segment and reconstruct and its
    own mode; changing only the mode recomputes only it; `--force extract` redoes it; status lists it."""
    wd = tmp_path / "c"
    first = run_pipeline(base, wd)
    assert [r.stage for r in first.records] == list(STAGE_NAMES)  # the eight stages as before
    assert colour_records(first) == [("color", False)]
    col = first.artifacts["color"]
    assert set(col.header["inputs"]) == {"segment", "reconstruct", "extract"}
    assert col.header["inputs"]["extract"] == first.artifacts["extract"].key
    n = len(first.artifacts["extract"]["vertices"])
    assert col["colors"].shape in ((n, 3), (0, 3)) and col.header["meta"]["used"] in ("views", "points", "mean")
    assert list(wd.glob("08_color.*.npz"))
    again = run_pipeline(base, wd)
    assert computed(again) == [] and colour_records(again) == [("color", True)]
    points = run_pipeline(replace(base, color="points"), wd)
    assert computed(points) == [] and colour_records(points) == [("color", False)]
    assert points.artifacts["color"].header["meta"]["used"] == "points"
    assert colour_records(run_pipeline(base, wd)) == [("color", True)]  # each mode keeps its artifact
    assert computed(run_pipeline(replace(base, octree_resolution=40), wd)) == ["extract"]
    forced = run_pipeline(base, wd, force="extract")
    assert computed(forced) == ["extract"] and colour_records(forced) == [("color", False)]
    assert colour_records(run_pipeline(base, wd, force="color")) == [("color", False)]
    none = run_pipeline(replace(base, color="none"), wd)
    assert computed(none) == [] and none.output_records == [] and "color" not in none.artifacts
    assert colour_records(run_pipeline(base, wd, until="extract")) == []
    res = CliRunner().invoke(app, ["status", str(wd), "--json"])
    import json

    rows = json.loads(res.stdout)["stages"]
    assert [r["stage"] for r in rows] == list(STAGE_NAMES) and rows[-1]["state"] == "done"
    run_pipeline(base, wd)
    rows = json.loads(CliRunner().invoke(app, ["status", str(wd), "--json"]).stdout)["stages"]
    assert [r["stage"] for r in rows] == [*STAGE_NAMES, "color"] and {r["state"] for r in rows} == {"done"}


def test_reconstruct_writes_colours_and_reports_them(base, tmp_path):
    import json

    from rpg_cli.io.mesh import load_mesh_with_colors

    args = ["reconstruct", str(OBJ), "--views", "9,18", "--steps", "2", "--octree-resolution", "32",
            "--weights", base.weights, "--recon-weights", base.recon_weights, "--json"]
    out = tmp_path / "c.ply"
    res = CliRunner().invoke(app, [*args, "-o", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [s["stage"] for s in doc["stages"]] == list(STAGE_NAMES)
    color = doc["color"]
    assert color["mode"] == "views" and color["key"] and len(color["views"]) == 2
    assert {"view", "image", "iou", "iou_raw", "weight", "used"} <= set(color["views"][0])
    v, _, c = load_mesh_with_colors(out)
    assert (c is not None) == (color["used"] != "none") and (c is None or c.shape == (len(v), 3))
    res = CliRunner().invoke(app, [a for a in args if a != "--json"] + ["-o", str(out)])
    assert res.exit_code == 0 and "silhouette IoU" in res.output  # the summary shows each view's quality
    assert any(line.split("│")[1].strip() == "color" for line in res.output.splitlines() if line.count("│") > 2)
    grey = tmp_path / "g.ply"
    res = CliRunner().invoke(app, [*args, "-o", str(grey), "--no-color"])
    assert res.exit_code == 0 and json.loads(res.stdout)["color"] is None
    assert load_mesh_with_colors(grey)[2] is None


def test_mask_refinement_is_a_reconstruct_parameter(base, tmp_path):
    """`mask_refine` keys the reconstruct stage only (none keeps the old key), moves the cameras
    deterministically, and carving only ever removes points."""
    from rpg_cli.errors import InputError

    wd = tmp_path / "w"
    plain = run_pipeline(replace(base, points_from="depth"), wd, until="select")
    refined = run_pipeline(replace(base, points_from="depth", mask_refine="cameras"), wd, until="select")
    assert computed(refined) == ["reconstruct", "select"]
    a, b = plain.artifacts["reconstruct"], refined.artifacts["reconstruct"]
    assert not np.allclose(np.asarray(a["w2c"])[1], np.asarray(b["w2c"])[1])
    assert np.allclose(np.asarray(a["w2c"])[0], np.asarray(b["w2c"])[0])  # the reference camera is the gauge
    assert len(a["points"]) == len(b["points"])
    assert {"inside_before", "inside_after"} <= set(b.header["meta"]["mask_refine"])
    carved = run_pipeline(replace(base, points_from="depth", mask_refine="carve"), wd, until="reconstruct")
    c = carved.artifacts["reconstruct"]
    assert np.allclose(np.asarray(c["w2c"]), np.asarray(b["w2c"]))  # the same cameras, then carving
    assert len(c["points"]) <= len(b["points"]) and "carve_kept" in c.header["meta"]["mask_refine"]
    again = run_pipeline(replace(base, points_from="depth", mask_refine="carve"), tmp_path / "w2", until="reconstruct")
    assert np.array_equal(np.asarray(again.artifacts["reconstruct"]["points"]), np.asarray(c["points"]))
    with pytest.raises(InputError, match="--mask-refine"):
        replace(base, mask_refine="sculpt").validate()


def _about_the_orbit_centre(w2c: torch.Tensor, fit: dict) -> torch.Tensor:
    """The fitted cameras `w2c [V, 4, 4]` back in a frame centred on their orbit's centre, which the fit into the
    cube moved to `fit["shift"]` (and scaled): world X ↦ X − shift, so `orbit_from_w2c` reads them again."""
    out = w2c.clone()
    out[:, :3, 3] = w2c[:, :3, 3] + w2c[:, :3, :3] @ torch.tensor(fit["shift"], dtype=w2c.dtype)
    return out


def test_hull_mode_solves_the_cameras_from_the_masks_and_takes_the_hulls_points(base, tmp_path):
    """`--mask-refine hull`: cameras from silhouette coherence (upright orbit cameras looking at the origin,
    view 0's azimuth in [-45°, 45°]), every point on the visual hull (inside every other view's mask),
    confidence in (0, 1], deterministic and cached like any reconstruct parameter."""
    from rpg_cli.geometry.silhouette import silhouette_keep
    from rpg_cli.geometry.silhouette_poses import orbit_from_w2c

    wd = tmp_path / "w"
    res = run_pipeline(replace(base, mask_refine="hull"), wd, until="reconstruct")
    art = res.artifacts["reconstruct"]
    meta = art.header["meta"]["mask_refine"]
    assert meta["coherence_px"] <= meta["coherence_start_px"]  # the network's cameras were one start
    assert -45.0 < meta["yaw_deg"] <= 45.0
    assert "cube_fit" not in meta  # several views keep the framing's scale and centre
    w2c = torch.from_numpy(np.asarray(art["w2c"]))
    az, el, dist = orbit_from_w2c(w2c)
    assert abs(math.degrees(float(az[0]))) <= 45.0 + 1e-6
    assert torch.allclose(w2c[:, 0, 1], torch.zeros(len(VIEWS), dtype=w2c.dtype), atol=1e-9)  # upright
    origin = w2c[:, :3, 3]  # the origin straight ahead of every camera
    assert torch.allclose(origin[:, :2], torch.zeros(len(VIEWS), 2, dtype=w2c.dtype), atol=1e-6)
    pts = torch.from_numpy(np.asarray(art["points"]))
    conf = np.asarray(art["conf"])
    assert len(pts) > 100 and bool((conf > 0).all() and (conf <= 1).all())
    masks = torch.from_numpy(np.asarray(res.artifacts["segment"]["recon_masks"], bool))
    keep = silhouette_keep(pts, torch.from_numpy(np.asarray(art["view_index"])), masks, w2c,
                           torch.from_numpy(np.asarray(art["intrinsics"])), margin_px=2.5)
    assert float(keep.float().mean()) > 0.99
    # the search ran on the same masks cut 4x finer (SILHOUETTE_SCALE), and the cameras came back in the
    # reconstruction input's pixels: the recon masks are those fine masks pooled, and the hull's points
    # project inside them (above)
    fine = torch.from_numpy(np.asarray(res.artifacts["segment"]["silhouette_masks"], bool))
    assert fine.shape == (masks.shape[0], 4 * masks.shape[1], 4 * masks.shape[2])
    pooled = torch.nn.functional.avg_pool2d(fine[:, None].float(), 4)[:, 0] > 0.5
    assert float((pooled == masks).float().mean()) > 0.98
    again = run_pipeline(replace(base, mask_refine="hull"), tmp_path / "w2", until="reconstruct")
    assert np.array_equal(np.asarray(again.artifacts["reconstruct"]["points"]), np.asarray(art["points"]))
    assert computed(run_pipeline(replace(base, mask_refine="hull"), wd, until="reconstruct")) == []


def test_hull_mode_with_one_view_inflates_its_silhouette(base, tmp_path):
    """`--mask-refine hull` with one image: the framed orbit camera at the assumed elevation, and the points of
    the mask's inflated solid: a front sheet facing the camera and a back sheet beyond the mid plane (normals
    away from it), every point on its pixel's ray, the front trusted more."""
    from rpg_cli.geometry.cameras import camera_centers
    from rpg_cli.geometry.silhouette import silhouette_keep
    from rpg_cli.geometry.silhouette_poses import orbit_from_w2c
    from rpg_cli.stages.reconstruct import SHEET_CONFIDENCE, SINGLE_VIEW_ELEVATION_DEG

    one = replace(base, images=base.images[:1], view_ids=base.view_ids[:1], mask_refine="hull")
    res = run_pipeline(one, tmp_path / "w", until="reconstruct")
    art = res.artifacts["reconstruct"]
    assert art.header["meta"]["mask_refine"]["inflated"] is True
    az, el, _ = orbit_from_w2c(_about_the_orbit_centre(torch.from_numpy(np.asarray(art["w2c"])),
                                                       art.header["meta"]["mask_refine"]["cube_fit"]))
    assert math.degrees(float(el[0])) == pytest.approx(SINGLE_VIEW_ELEVATION_DEG, abs=0.05)
    assert abs(math.degrees(float(az[0]))) <= 45.0 + 1e-6
    w2c = torch.from_numpy(np.asarray(art["w2c"]))
    pts = torch.from_numpy(np.asarray(art["points"])).double()
    lo, hi = pts.min(0).values, pts.max(0).values  # a photo frames its object as it likes: fitted into the cube
    assert float((hi - lo).max()) == pytest.approx(2.0, abs=1e-4) and float((hi + lo).abs().max()) < 1e-4
    nrm = torch.from_numpy(np.asarray(art["normals"])).double()
    conf = np.asarray(art["conf"])
    assert set(np.unique(conf).tolist()) == set(SHEET_CONFIDENCE) and (np.asarray(art["view_index"]) == 0).all()
    cam = camera_centers(w2c)[0]
    forward = -cam / cam.norm()  # the optical axis (the camera looks at the origin)
    ahead = (pts @ forward)  # signed distance past the mid plane
    front = torch.from_numpy(conf == max(SHEET_CONFIDENCE))
    assert float((ahead[front] <= 1e-4).double().mean()) > 0.95 and float((ahead[~front] >= -1e-4).double().mean()) > 0.95
    facing = ((nrm * (cam - pts)).sum(-1) > 0)
    assert float(facing[front].double().mean()) > 0.8 and float(facing[~front].double().mean()) < 0.2
    masks = torch.from_numpy(np.asarray(res.artifacts["segment"]["recon_masks"], bool))
    keep = silhouette_keep(pts.float(), torch.zeros(len(pts), dtype=torch.long), masks, w2c,
                           torch.from_numpy(np.asarray(art["intrinsics"])), margin_px=1.0)
    assert bool(keep.all())
    again = run_pipeline(one, tmp_path / "w2", until="reconstruct")
    assert np.array_equal(np.asarray(again.artifacts["reconstruct"]["points"]), np.asarray(art["points"]))


def test_mask_refinement_default_follows_the_recon_checkpoint(base, random_models, tmp_path):
    import json
    import shutil

    from rpg_cli.errors import RpgError
    from rpg_cli.stages.model_configs import read_recon_config

    _, recon = random_models
    rec = tmp_path / "recon_carve"
    shutil.copytree(recon, rec)
    cfg = json.loads((rec / "config.json").read_text())
    cfg["rpg"]["mask_refine"] = "carve"
    (rec / "config.json").write_text(json.dumps(cfg))
    wd = tmp_path / "w"
    by_default = run_pipeline(replace(base, recon_weights=str(rec)), wd, until="reconstruct")
    assert by_default.params.mask_refine == "carve"
    assert computed(run_pipeline(replace(base, recon_weights=str(rec), mask_refine="carve"), wd, until="reconstruct")) == []
    assert run_pipeline(base, tmp_path / "w2", until="reconstruct").params.mask_refine == "none"
    cfg["rpg"]["mask_refine"] = {"views": "carve", "one_view": "hull"}  # a recommendation per view count
    (rec / "config.json").write_text(json.dumps(cfg))
    read_recon_config.cache_clear()
    two = replace(base, recon_weights=str(rec))
    one = replace(two, images=base.images[:1], view_ids=base.view_ids[:1])
    assert run_pipeline(two, tmp_path / "w4", until="segment").params.mask_refine == "carve"
    assert run_pipeline(one, tmp_path / "w5", until="segment").params.mask_refine == "hull"
    cfg["rpg"]["mask_refine"] = {"views": "carve", "single": "hull"}
    (rec / "config.json").write_text(json.dumps(cfg))
    read_recon_config.cache_clear()
    with pytest.raises(RpgError, match="mask_refine"):
        run_pipeline(two, tmp_path / "w6", until="reconstruct")
    cfg["rpg"]["mask_refine"] = "sculpt"
    (rec / "config.json").write_text(json.dumps(cfg))
    read_recon_config.cache_clear()
    with pytest.raises(RpgError, match="mask_refine"):
        run_pipeline(replace(base, recon_weights=str(rec)), tmp_path / "w3", until="reconstruct")


def test_hull_clip_keeps_the_mesh_inside_the_masks_cones(base, tmp_path):
    """With cameras from the masks (`--mask-refine hull`) the extracted solid is clipped to their visual hull:
    every vertex lies inside every view's cone (within a grid cell); `--no-hull-clip` and the network's own
    cameras (`--mask-refine none`) leave the decoded field alone, and only the extract stage is recomputed."""
    from rpg_cli.geometry.carving import signed_mask_distance, visual_hull_sdf
    from rpg_cli.stages.extract import clips_to_hull

    hull = replace(base, mask_refine="hull", init="random", octree_resolution=48, color="none")
    wd = tmp_path / "w"
    clipped = run_pipeline(hull, wd)
    assert clipped.artifacts["extract"].header["params"]["hull_clip"]["margin_px"] == 1.0
    meta = clipped.artifacts["extract"].header["meta"]
    assert meta["hull_clipped"] is True
    assert meta["hull_turn_deg"] in (0, 90, 180, 270) and len(meta["hull_kept_turns"]) == 4
    k = meta["hull_turn_deg"] // 90
    assert meta["hull_kept"] == meta["hull_kept_turns"][k] and len(meta["hull_iou_turns"]) == 4
    assert meta["hull_iou"] == meta["hull_iou_turns"][k] >= meta["hull_iou_turns"][0]  # a turn only where it fits
    assert meta["hull_kept"] >= meta["hull_kept_turns"][0]  # better, inside the hull no less
    free = run_pipeline(replace(hull, hull_clip=False), wd)
    assert computed(free) == ["extract"] and free.artifacts["extract"].header["params"]["hull_clip"] is False
    rec, seg = clipped.artifacts["reconstruct"], clipped.artifacts["segment"]
    sd = signed_mask_distance(torch.from_numpy(np.asarray(seg["recon_masks"], bool)))
    w2c, K = (torch.from_numpy(np.asarray(rec[k])) for k in ("w2c", "intrinsics"))
    cell = 2.02 / 48
    inside = [visual_hull_sdf(torch.from_numpy(np.asarray(r.artifacts["extract"]["vertices"])), sd, w2c, K)
              for r in (clipped, free)]
    assert float(inside[0].min()) > -cell - 6.0 / float(K[:, 0, 0].min())  # a cell, and the 1-pixel margin at depth ≤ 6
    assert float(inside[1].min()) < -3 * cell  # random weights' solid spills far over the masks unclipped
    assert not clips_to_hull(replace(hull, mask_refine="none"))
    assert clips_to_hull(replace(hull, mask_refine="none", gt_cameras="transforms.json"))
    none = run_pipeline(replace(hull, mask_refine="none"), tmp_path / "n", until="extract")
    assert none.artifacts["extract"].header["params"]["hull_clip"] is False
    assert set(none.artifacts["extract"].header["inputs"]) == {"denoise"}


def test_candidates_keep_the_sample_that_agrees_best_with_the_silhouettes(base, tmp_path):
    """`--candidates N`: modulate draws one noise per seed seed … seed+N−1 (the first is the single run's),
    denoise carries all N, and extract keeps the one whose coarse solid has the best mean silhouette IoU
    (recorded with every score); one candidate keeps the earlier keys; a run without views cannot choose."""
    from rpg_cli.errors import InputError
    from rpg_cli.stages.extract import candidate_scores, latents_to_mesh

    hull = replace(base, mask_refine="hull", octree_resolution=32, color="none")
    wd = tmp_path / "w"
    one = run_pipeline(hull, wd)
    from rpg_cli.stages.common import StageContext

    ctx = StageContext(params=replace(hull, candidates=3), device="cpu")
    three = run_pipeline(replace(hull, candidates=3), wd, ctx=ctx)
    assert computed(three) == ["modulate", "denoise", "extract"]
    z_noise = np.asarray(three.artifacts["modulate"]["z_noise"])
    assert z_noise.shape[0] == 3
    np.testing.assert_array_equal(z_noise[0], np.asarray(one.artifacts["modulate"]["z_noise"]))
    assert not np.array_equal(z_noise[1], z_noise[2])
    z = torch.from_numpy(np.asarray(three.artifacts["denoise"]["z_data"]))
    assert z.shape[0] == 3
    meta = three.artifacts["extract"].header["meta"]
    scores = meta["candidate_iou"]
    assert len(scores) == 3 and meta["candidate"] == int(np.argmax(scores)) and meta["candidate_seed"] == meta["candidate"]
    # the scores are the candidates' own: recomputed from the stage's inputs, and the mesh is the chosen one's
    rec, seg = three.artifacts["reconstruct"], three.artifacts["segment"]
    views = (seg["recon_masks"], rec["w2c"], rec["intrinsics"])
    params = three.artifacts["extract"].header["params"]
    again, _ = candidate_scores(ctx, z, params, views, hull=views)
    assert [round(float(x), 4) for x in again] == scores
    v, f, _, _ = latents_to_mesh(ctx, z[meta["candidate"]], params, hull=views)
    np.testing.assert_array_equal(np.asarray(three.artifacts["extract"]["vertices"]), v.numpy().astype(np.float32))
    assert "candidates" not in one.artifacts["modulate"].header["params"]
    assert computed(run_pipeline(hull, wd)) == []  # one candidate: the earlier artifacts, by their keys
    with pytest.raises(InputError, match="--candidates"):
        replace(hull, candidates=0).validate()
    with pytest.raises(InputError, match="--candidates"):
        RunParams(cloud="c.ply", candidates=2).validate()


def test_reconstruct_reports_the_chosen_candidate(base, tmp_path):
    import json

    args = ["reconstruct", str(OBJ), "--views", "9,18", "--steps", "2", "--octree-resolution", "32",
            "--weights", base.weights, "--recon-weights", base.recon_weights, "--mask-refine", "hull", "--no-color"]
    res = CliRunner().invoke(app, [*args, "--candidates", "2", "--json", "-o", str(tmp_path / "a.ply")])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    chosen = doc["candidates"]
    assert doc["params"]["candidates"] == 2 and len(chosen["ious"]) == 2
    assert chosen["index"] == max(range(2), key=lambda i: (chosen["ious"][i], -i)) and chosen["seed"] == chosen["index"]
    res = CliRunner().invoke(app, [*args, "--candidates", "2", "-o", str(tmp_path / "a.ply")])
    assert res.exit_code == 0 and f"sample: seed {chosen['seed']} of 2 candidates" in res.output
    one = json.loads(CliRunner().invoke(app, [*args, "--json", "-o", str(tmp_path / "b.ply")]).stdout)
    assert one["candidates"] is None and one["params"]["candidates"] == 1  # the random model records none
    assert one["silhouette_fit"] is None and one["params"]["fit_steps"] == 0
    fitted = CliRunner().invoke(app, [*args, "--fit-steps", "2", "--json", "-o", str(tmp_path / "f.ply")])
    assert fitted.exit_code == 0, fitted.output
    fit = json.loads(fitted.stdout)["silhouette_fit"]
    assert fit["steps"] == 2 and fit["rays"] > 0 and 0.0 <= fit["covered_last"] <= 1.0
    res = CliRunner().invoke(app, [*args, "--fit-steps", "2", "-o", str(tmp_path / "f.ply")])
    assert res.exit_code == 0 and "silhouette fit: 2 steps, mask rays meeting the solid" in res.output
    res = CliRunner().invoke(app, [*args, "--candidates", "0", "-o", str(tmp_path / "c.ply")])
    assert res.exit_code == 2 and "--candidates" in res.output and not (tmp_path / "c.ply").exists()


def test_fit_steps_fit_the_chosen_sample_to_the_silhouettes_where_the_solid_is_clipped(base, tmp_path):
    """`--fit-steps N`: extract fits the chosen sample's latents to the masks (the fit's settings are the stage's
    parameters, so only extract reruns), reports it, and meshes the fitted latents (`fit_to_silhouettes`,
    reproducible from the stage's inputs); 0 keeps the earlier keys; without a hull clip there is no fit."""
    from rpg_cli.errors import InputError
    from rpg_cli.stages.common import StageContext
    from rpg_cli.stages.extract import fit_to_silhouettes, latents_to_mesh

    hull = replace(base, mask_refine="hull", octree_resolution=32, color="none")
    wd = tmp_path / "w"
    plain = run_pipeline(replace(hull, fit_steps=0), wd)
    assert "silhouette_fit" not in plain.artifacts["extract"].header["params"]
    ctx = StageContext(params=replace(hull, fit_steps=4), device="cpu")
    fitted = run_pipeline(replace(hull, fit_steps=4), wd, ctx=ctx)
    assert computed(fitted) == ["extract"]
    params = fitted.artifacts["extract"].header["params"]
    assert params["silhouette_fit"]["steps"] == 4 and params["silhouette_fit"]["version"] >= 1
    report = fitted.artifacts["extract"].header["meta"]["silhouette_fit"]
    assert report["steps"] == 4 and report["rays"] > 0 and report["rms_change"] > 0
    rec, seg = fitted.artifacts["reconstruct"], fitted.artifacts["segment"]
    views = (seg["recon_masks"], rec["w2c"], rec["intrinsics"])
    z0 = torch.from_numpy(np.asarray(fitted.artifacts["denoise"]["z_data"]))
    z, again, _ = fit_to_silhouettes(ctx, z0, params, views, seg["silhouette_masks"], seed=hull.seed)
    assert again == report
    v, _, _, _ = latents_to_mesh(ctx, z, params, hull=views)
    np.testing.assert_array_equal(np.asarray(fitted.artifacts["extract"]["vertices"]), v.numpy().astype(np.float32))
    before, after = (np.asarray(r.artifacts["extract"]["vertices"]) for r in (plain, fitted))
    assert before.shape != after.shape or not np.array_equal(before, after)  # the fit moved the surface
    assert computed(run_pipeline(replace(hull, fit_steps=0), wd)) == []  # no fit: the earlier artifacts
    none = run_pipeline(replace(hull, mask_refine="none", fit_steps=4), tmp_path / "n", until="extract")
    assert "silhouette_fit" not in none.artifacts["extract"].header["params"]  # no hull clip, no fit
    with pytest.raises(InputError, match="--fit-steps"):
        replace(hull, fit_steps=-1).validate()
