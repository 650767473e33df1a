"""Vertex colours that match the views (issue 16's test): a corpus car from the test split painted in two
colours (body red, cabin and wheels blue), rendered with ambient light only, reconstructed with
`--gt-cameras` by the shipped rpg-tiny at the tests' settings (10 steps, octree 64).

A vertex's part is that of the nearest GT surface point in the run's canonical frame (the frame the
GT cameras are mapped into), so a vertex is held to the colour the cameras put there. Two checks:

- the colouring step on the GT surface itself (exact geometry, the run's own segment and reconstruct
  artifacts): ≥ 90 % of the visible vertices within 0.1 of their part's colour (measured 97.6 %);
- the whole pipeline, CLI to .glb: the generated mesh is rpg-tiny's, whose shape errors (a cabin a bit
  too long) move some vertices onto the other part; measured 90.8 %, asserted ≥ 85 % so that a
  retrained rpg-tiny does not fail it by a hair.

The same run checks `--preview` (input views beside their renders, tiles ≥ 256 px) and `--save-cameras`
(intrinsics of the original images).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from rpg_cli.cache import Artifact, read_artifact
from rpg_cli.cli.app import app
from rpg_cli.corpus import make_shape
from rpg_cli.geometry.cameras import dataset_cameras_to_canonical, load_transforms
from rpg_cli.io.images import list_images
from rpg_cli.io.mesh import load_mesh_with_colors, mesh_bytes
from rpg_cli.pipeline import RunParams
from rpg_cli.render.dataset import c2w_opengl, normalise_world, world_to_yup, yup_to_world
from rpg_cli.render.protocols import make_cameras
from rpg_cli.render.raster import Light, render_views
from rpg_cli.stages import color as color_step
from rpg_cli.stages.common import StageContext

RED = np.array([0.85, 0.2, 0.15], np.float32)
BLUE = np.array([0.15, 0.35, 0.85], np.float32)
SIZE = 256
DORA4 = (9, 18, 19, 20)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """render_cond/ of the two-colour car (the dora4 views of the bench protocol, 4 images) and one CLI run."""
    root = tmp_path_factory.mktemp("two_colour")
    rc = root / "render_cond"
    rc.mkdir()
    shape = make_shape("car", 200013)
    v, f = shape.mesh(96)
    colors = torch.from_numpy(np.where((shape.part_id(v) == 0)[:, None].numpy(), RED, BLUE))
    world, _, _ = normalise_world(yup_to_world(v))
    cams = make_cameras("bench", 24, SIZE, 0)
    ids = list(DORA4)
    renders = render_views(world, f, cams.K[ids], cams.w2c[ids], SIZE, SIZE, vertex_colors=colors,
                           light=Light(ambient=1.0, diffuse=0.0))
    c2w = c2w_opengl(cams.w2c[ids])
    frames = []
    for k, r in enumerate(renders):
        Image.fromarray(r.rgba.numpy()).save(rc / f"{k:03d}.png")
        frames.append({"file_path": f"{k:03d}.png", "camera_angle_x": float(cams.fov[ids[k]]),
                       "transform_matrix": c2w[k].tolist()})
    (rc / "transforms.json").write_text(json.dumps({"frames": frames, "aabb": [[-0.5] * 3, [0.5] * 3]}))
    (rc / "mesh.ply").write_bytes(mesh_bytes(world_to_yup(world).numpy(), f.numpy(), "ply", colors.numpy()))
    out = root / "car.glb"
    res = CliRunner().invoke(app, [
        "reconstruct", str(rc), "-o", str(out), "--views", "all", "--gt-cameras", "--steps", "10",
        "--octree-resolution", "64", "--preview", str(root / "preview.png"),
        "--save-cameras", str(root / "cameras.json"), "--json"])
    assert res.exit_code == 0, res.output
    # the GT surface in the run's canonical frame, with its part colours
    gv, gf, gc = load_mesh_with_colors(rc / "mesh.ply")
    tj = load_transforms(rc)
    _, S = dataset_cameras_to_canonical(tj.w2c.double(), ref_index=0)
    g = yup_to_world(torch.from_numpy(gv)).double() @ S[:3, :3].T.double() + S[:3, 3].double()
    return {"root": root, "rc": rc, "out": out, "summary": json.loads(res.stdout), "cams": tj,
            "gt": (g.float().numpy(), gf, gc.astype(np.float32) / 255.0)}


def part_colour_agreement(vertices, colors, seen, gt) -> float:
    """Fraction of the seen vertices whose colour is within 0.1 (every channel) of the nearest GT point's."""
    g, _, gc = gt
    _, nn = cKDTree(g).query(np.asarray(vertices, np.float64))
    ok = np.abs(np.asarray(colors, np.float32) - gc[nn]).max(1) <= 0.1
    return float(ok[np.asarray(seen, bool)].mean())


def work_artifact(scene, stage: str):
    (p,) = (scene["root"] / "car.rpg").glob(f"*_{stage}.*.npz")
    return read_artifact(p)


def test_the_colouring_step_on_exact_geometry_matches_the_parts(scene):
    g, gf, _ = scene["gt"]
    files = list_images(scene["rc"])
    params = RunParams(images=tuple(str(f) for f in files), view_ids=tuple(range(len(files))))
    extract = Artifact(stage="extract", key="gt", arrays={"vertices": g, "faces": gf}, header={}, path=None)
    inputs = {"segment": work_artifact(scene, "segment"), "reconstruct": work_artifact(scene, "reconstruct"),
              "extract": extract}
    out = color_step.run(StageContext(params=params), inputs, color_step.params(params, None))
    assert out.meta["used"] == "views" and all(v["iou"] > 0.97 for v in out.meta["views"])
    seen = out.arrays["seen"]
    assert 0.5 < seen.mean() < 0.95
    assert part_colour_agreement(g, out.arrays["colors"], seen, scene["gt"]) >= 0.9


def test_reconstruct_writes_a_glb_coloured_like_the_views(scene):
    col = scene["summary"]["color"]
    assert col["mode"] == col["used"] == "views" and not col["notes"]
    assert [v["used"] for v in col["views"]] == [True] * 4 and all(v["iou"] > 0.7 for v in col["views"])
    v, f, c = load_mesh_with_colors(scene["out"])
    assert c is not None and c.shape == (len(v), 3)
    c = c.astype(np.float32) / 255.0
    # colours vary over the mesh: both paints cover a good part of it
    near_red = (np.abs(c - RED).max(1) <= 0.1).mean()
    near_blue = (np.abs(c - BLUE).max(1) <= 0.1).mean()
    assert near_red > 0.25 and near_blue > 0.1, (near_red, near_blue)
    seen = work_artifact(scene, "color")["seen"]
    assert part_colour_agreement(v, c, seen, scene["gt"]) >= 0.85


def test_preview_pairs_each_view_with_its_render(scene):
    with Image.open(scene["root"] / "preview.png") as im:
        w, h = im.size
        rgb = np.asarray(im.convert("RGB")).astype(np.float32) / 255.0
    # four (input | render) pairs two to a row, then the two novel views: 3 rows of tiles ≥ 256 px
    assert 4 * 256 <= w <= 4 * 300 and 3 * 256 <= h <= 3 * 320
    for paint in (RED, BLUE):  # both colours appear in the renders (right half of the first row) too
        right = rgb[: h // 3, w // 4 : w // 2]
        assert (np.abs(right - paint).max(-1) <= 0.1).mean() > 0.01


def test_saved_cameras_hold_the_original_images_intrinsics(scene):
    doc = json.loads((scene["root"] / "cameras.json").read_text())
    assert len(doc["frames"]) == 4
    tj = scene["cams"]
    for fr, K in zip(doc["frames"], tj.intrinsics):
        assert (fr["w"], fr["h"]) == (SIZE, SIZE)
        assert fr["fl_x"] == pytest.approx(float(K[0, 0]), rel=1e-5) and fr["fl_y"] == pytest.approx(float(K[1, 1]), rel=1e-5)
        assert fr["cx"] == pytest.approx(SIZE / 2, abs=1e-3) and fr["cy"] == pytest.approx(SIZE / 2, abs=1e-3)
        assert fr["camera_angle_x"] == pytest.approx(2 * math.atan(SIZE / (2 * fr["fl_x"])))
    back = load_transforms(scene["root"] / "cameras.json")  # reads fl_x…h back, no image needed
    assert back.width == SIZE and torch.allclose(back.intrinsics, tj.intrinsics, rtol=1e-5)
