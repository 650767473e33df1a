"""Appearance: seeded materials, procedural textures, Blinn-Phong gloss, depth-peeled transparency,
`--appearance` plumbing — and the flat default left byte-identical."""

from __future__ import annotations

import colorsys
import hashlib
import json
import math
import random

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image
from typer.testing import CliRunner

from rpg_cli.cli.app import app
from rpg_cli.corpus import make_shape
from rpg_cli.corpus.appearance import draw_color, mesh_appearance, shape_appearance
from rpg_cli.errors import InputError
from rpg_cli.render import Light, bench_cameras, render_mesh, render_views
from rpg_cli.render.appearance import (TEXTURES, Appearance, DirectionalLight, Lighting, Material, texture_albedo,
                                       texture_weight)
from rpg_cli.render.raster import peel_layers

runner = CliRunner()
D, S = 3.0, 64  # camera at (0, 0, −D) looking along +z; S×S pixels
AMBIENT_ONLY = Lighting(lights=(), ambient=(1.0, 1.0, 1.0))


def _camera(fov_deg: float = 40.0):
    f = 0.5 * S / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0, S / 2], [0, f, S / 2], [0, 0, 1.0]])
    w2c = torch.eye(4)
    w2c[2, 3] = D
    return K, w2c


def _spheres(*radii: float, subdivisions: int = 4):
    """Concentric icospheres as one mesh: vertices, faces, and the index of each face's sphere."""
    vs, fs, ids, n = [], [], [], 0
    for i, r in enumerate(radii):
        m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=r)
        vs.append(torch.tensor(m.vertices, dtype=torch.float32))
        fs.append(torch.tensor(m.faces, dtype=torch.long) + n)
        ids.append(torch.full((len(m.faces),), i, dtype=torch.long))
        n += len(m.vertices)
    return torch.cat(vs), torch.cat(fs), torch.cat(ids)


def _render(v, f, appearance, **kw):
    K, w2c = _camera()
    return render_mesh(v, f, K, w2c, S, S, appearance=appearance, **kw)


# --- the flat default ----------------------------------------------------------------------------------
# sha256 of the RGBA bytes of 2 bench views at 48² of a 0.3-radius icosphere (subdivisions 3), computed
# with the renderer as it was before appearance existed (runs/look/golden.py of the change).
FLAT_GOLDEN = {
    "grey": "9e81d4a9a4c85aec9b7dd38133dd32e7b24bf548ff2fe356f770218632abc14a",
    "vcol": "cc4c7772d2a8a0aedffc058137f1a80deca0a85b2e8c8b08cb07c5d04b620346",
    "fcol_flat": "d8bad09e14c30d0f4bd5990f533d217c5d49503039689e9cd64a31f97e283ac8",
    # two values: this one config rounds differently on AVX-512 (the Xeon the hashes were made on) and on
    # an AVX2-only EPYC (measured 2026-12-20; every other config hashes the same on both)
    "ambient_only": ("193ba57a22e23ee0f45dedec77f40f2bbd37eca4e9748b09eafceb51964aec5b",
                     "3efd60a8b41e99acf5742858b5a9cdb9873765c7f874f67a5f076aaddd4e37b2"),
    "dirlight": "0e5e1c1452674d7f8c25d831b3821ac8a0329f5b61650c02875c5c3f6f6b63e6",
}


def test_flat_renders_unchanged():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    f = torch.tensor(m.faces, dtype=torch.long)
    cams = bench_cameras(2, 48, seed=7)
    cols = (v + 0.5).clamp(0, 1)
    fcols = torch.arange(f.shape[0])[:, None] * torch.tensor([0.37, 0.59, 0.11]) % 1.0
    cfgs = {
        "grey": dict(), "vcol": dict(vertex_colors=cols), "fcol_flat": dict(face_colors=fcols, smooth=False),
        "ambient_only": dict(vertex_colors=cols, light=Light(ambient=1.0, diffuse=0.0)),
        "dirlight": dict(vertex_colors=cols, light=Light(direction=(0.3, -0.2, 0.9), ambient=0.2, diffuse=0.9)),
    }
    for name, kw in cfgs.items():
        out = render_views(v * 0.6, f, cams.K, cams.w2c, 48, 48, appearance=None, **kw)
        h = hashlib.sha256(b"".join(r.rgba.numpy().tobytes() for r in out)).hexdigest()
        golden = FLAT_GOLDEN[name]
        assert h in ((golden,) if isinstance(golden, str) else golden), name
        assert all(r.opaque_depth is None for r in out)


# --- seeded materials ------------------------------------------------------------------------------------
def _shape_app(family: str, seed: int):
    shape = make_shape(family, seed)
    v, f = shape.mesh(32)
    return shape, v, f, shape_appearance(shape, v, f)


def test_appearance_deterministic_and_varied():
    _, v, f, a = _shape_app("chair", 3)
    _, v2, f2, b = _shape_app("chair", 3)
    assert torch.equal(v, v2) and a.materials == b.materials and a.lighting == b.lighting
    assert torch.equal(a.face_material, b.face_material)
    others = [_shape_app("chair", s)[3] for s in (4, 5, 6)] + [_shape_app("vase", 3)[3]]
    assert len({o.materials[0] for o in others} | {a.materials[0]}) == 5
    assert len({o.lighting for o in others} | {a.lighting}) == 5
    assert not a.transparent()  # legacy families mark no glass
    # every material is used by some face and parts sharing a builder colour share a material
    assert set(a.face_material.tolist()) == set(range(len(a.materials)))


def test_palette_is_wide():
    rng = random.Random(0)
    hsv = np.array([colorsys.rgb_to_hsv(*draw_color(rng)) for _ in range(400)])
    assert (hsv[:, 2] < 0.1).mean() > 0.05  # near-black
    assert ((hsv[:, 2] > 0.86) & (hsv[:, 1] < 0.1)).mean() > 0.05  # near-white
    assert (hsv[:, 1] > 0.8).mean() > 0.05 and ((hsv[:, 1] > 0.1) & (hsv[:, 1] < 0.45)).mean() > 0.15
    assert np.histogram(hsv[hsv[:, 1] > 0.5, 0], bins=6, range=(0, 1))[0].min() > 3  # every hue


class _FakeShape:
    """Duck-typed Shape: a glass sphere (part 0) around an opaque one (part 1)."""

    category, seed, glass_parts = "test-glass", 0, (0,)
    parts = [(None, (0.9, 0.9, 0.9)), (None, (0.4, 0.1, 0.4))]

    def part_id(self, xyz):
        return (torch.as_tensor(xyz).norm(dim=-1) < 0.6).long()


def test_glass_parts_become_glass():
    v, f, which = _spheres(0.8, 0.4, subdivisions=2)
    a = shape_appearance(_FakeShape(), v, f)
    mats = [a.materials[i] for i in a.face_material.tolist()]
    assert all(m.transparent and m.opacity <= 0.35 and m.specular >= 0.6 for m, w in zip(mats, which) if w == 0)
    assert all(not m.transparent for m, w in zip(mats, which) if w == 1)
    assert a.transparent()


# --- shading ------------------------------------------------------------------------------------------------
def test_specular_brightens_only_the_highlight():
    v, f, _ = _spheres(0.6)
    l_dir = torch.tensor([0.3, -0.4, -1.0])
    lighting = Lighting(lights=(DirectionalLight(tuple(l_dir.tolist()), (0.8, 0.8, 0.8)),), ambient=(0.1, 0.1, 0.1))
    dull = Appearance.uniform(Material(color=(0.2, 0.2, 0.2)), f.shape[0], lighting=lighting)
    shiny = Appearance.uniform(Material(color=(0.2, 0.2, 0.2), specular=0.8, shininess=60.0), f.shape[0],
                               lighting=lighting)
    a, b = _render(v, f, dull), _render(v, f, shiny)
    assert torch.equal(a.mask, b.mask)
    K, _ = _camera()
    ii, jj = a.mask.nonzero(as_tuple=True)
    ray = torch.stack([(jj + 0.5 - S / 2) / K[0, 0], (ii + 0.5 - S / 2) / K[1, 1], torch.ones_like(jj, dtype=torch.float32)], -1)
    hit = ray * a.depth[a.mask][:, None] - torch.tensor([0.0, 0.0, D])  # world = camera − (0, 0, D)
    n = hit / hit.norm(dim=-1, keepdim=True)
    view = -hit - torch.tensor([0.0, 0.0, D])
    h = view / view.norm(dim=-1, keepdim=True) + l_dir / l_dir.norm()
    ndh = (n * h / h.norm(dim=-1, keepdim=True)).sum(-1)
    diff = b.rgba[a.mask][:, :3].float().mean(-1) - a.rgba[a.mask][:, :3].float().mean(-1)
    assert (ndh > 0.995).sum() >= 3 and float(diff[ndh > 0.995].min()) > 80
    assert float(diff[ndh < 0.8].abs().max()) <= 1.0
    assert float(diff.min()) >= 0


def test_transparent_shell_blends_inner_sphere_front_to_back():
    v, f, which = _spheres(0.8, 0.4)
    c1, c2, alpha = (0.9, 0.2, 0.1), (0.1, 0.3, 0.9), 0.3
    app = Appearance((Material(color=c1, opacity=alpha), Material(color=c2)), which, lighting=AMBIENT_ONLY)
    r = _render(v, f, app)
    c1, c2 = torch.tensor(c1), torch.tensor(c2)
    centre = r.rgba[S // 2, S // 2].float()
    assert torch.allclose(centre[:3], (alpha * c1 + (1 - alpha) * c2) * 255, atol=1.0) and centre[3] == 255
    # through the shell only: its front and back surface, then the white backdrop; alpha stays 255
    ring = r.rgba[S // 2, S // 2 + 17].float()
    exp = alpha * c1 + (1 - alpha) * alpha * c1 + (1 - alpha) ** 2 * torch.ones(3)
    assert torch.allclose(ring[:3], exp * 255, atol=1.0) and ring[3] == 255
    # depth is the first surface, opaque_depth the inner sphere's; the mask is the outer silhouette
    assert abs(float(r.depth[S // 2, S // 2]) - (D - 0.8)) < 5e-3
    assert abs(float(r.opaque_depth[S // 2, S // 2]) - (D - 0.4)) < 5e-3
    assert math.isinf(float(r.opaque_depth[S // 2, S // 2 + 17])) and bool(r.mask[S // 2, S // 2 + 17])
    # straight alpha: pure glass gets alpha 1 − (1 − α)², coloured by the glass alone
    r2 = _render(v, f, Appearance(app.materials, which, lighting=AMBIENT_ONLY, backdrop=None))
    ring2 = r2.rgba[S // 2, S // 2 + 17].float()
    assert abs(float(ring2[3]) - (1 - (1 - alpha) ** 2) * 255) <= 1.0
    assert torch.allclose(ring2[:3], c1 * 255, atol=1.0)
    assert torch.equal(r2.rgba[S // 2, S // 2], r.rgba[S // 2, S // 2]) and int(r2.rgba[0, 0, 3]) == 0


def test_depth_peeling_three_glass_layers_and_layer_limit():
    v, f, which = _spheres(0.9, 0.7, 0.5, 0.3)
    cols = [(0.9, 0.1, 0.1), (0.1, 0.9, 0.1), (0.1, 0.1, 0.9), (0.8, 0.8, 0.2)]
    alphas = [0.25, 0.4, 0.5, 1.0]
    mats = tuple(Material(color=c, opacity=a) for c, a in zip(cols, alphas))
    centre = []
    for layers in (6, 2):
        r = _render(v, f, Appearance(mats, which, lighting=AMBIENT_ONLY, layers=layers))
        centre.append(r.rgba[S // 2, S // 2, :3].float())
    T, exp = 1.0, torch.zeros(3)
    for c, a in zip(cols, alphas):  # the front surfaces of the four spheres, front to back
        exp += T * a * torch.tensor(c)
        T *= 1 - a
    assert torch.allclose(centre[0], exp * 255, atol=1.0)
    # only the two front-most layers: the rest of the light comes from the backdrop
    T2 = (1 - alphas[0]) * (1 - alphas[1])
    exp2 = alphas[0] * torch.tensor(cols[0]) + (1 - alphas[0]) * alphas[1] * torch.tensor(cols[1]) + T2
    assert torch.allclose(centre[1], exp2 * 255, atol=1.0)


def test_peel_layers_sorts_ranks_and_merges_shared_edges():
    pix = torch.tensor([5, 0, 0, 0, 5, 0])
    depth = torch.tensor([2.0, 3.0, 1.0, 1.0 + 1e-7, 1.0, 2.0])
    face = torch.tensor([0, 1, 2, 3, 4, 5])
    p, d, fc, rank = peel_layers(pix, depth, face, k=2)
    assert p.tolist() == [0, 0, 5, 5] and d.tolist() == [1.0, 2.0, 1.0, 2.0]
    assert rank.tolist() == [0, 1, 0, 1] and fc.tolist()[1] == 5


def test_textures_vary_over_the_surface_and_stick_to_it():
    v, f, _ = _spheres(0.6, subdivisions=3)
    for tex in TEXTURES:
        m = Material(color=(0.8, 0.7, 0.2), color2=(0.1, 0.2, 0.6), texture=tex, frequency=3.0, warp=0.5)
        r = _render(v, f, Appearance.uniform(m, f.shape[0], lighting=AMBIENT_ONLY))
        spread = float(r.rgba[r.mask][:, :3].float().std(0).max())
        assert (spread == 0) if tex == "plain" else (spread > 12), tex
    # evaluated in the object frame: moving the mesh but not tex_coords keeps the colours of its points
    m = Material(color=(0.8, 0.7, 0.2), color2=(0.1, 0.2, 0.6), texture="marble", frequency=2.0, warp=2.0)
    p = torch.rand(200, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    assert torch.equal(texture_albedo(m, p), texture_albedo(m, p.clone()))
    a = _render(v, f, Appearance.uniform(m, f.shape[0], lighting=AMBIENT_ONLY, tex_coords=v))
    b = _render(v + torch.tensor([0.05, 0.0, 0.0]), f, Appearance.uniform(m, f.shape[0], lighting=AMBIENT_ONLY,
                                                                         tex_coords=v))
    c = _render(v + torch.tensor([0.05, 0.0, 0.0]), f, Appearance.uniform(m, f.shape[0], lighting=AMBIENT_ONLY))
    both = a.mask & b.mask
    assert float((a.rgba[both] != b.rgba[both]).any(-1).float().mean()) > 0.3  # the pattern moved with the mesh
    assert not torch.equal(b.rgba, c.rgba)  # and world-frame evaluation differs
    checker = Material(texture="checker", frequency=1.0)
    w = texture_weight(checker, torch.tensor([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [1.5, 1.5, 0.5], [-0.5, 0.5, 0.5]]))
    assert w.tolist() == [0.0, 1.0, 0.0, 1.0]


def test_bad_appearance_inputs():
    v, f, which = _spheres(0.5, subdivisions=1)
    with pytest.raises(InputError, match="face_material"):
        _render(v, f, Appearance((Material(),), which[:-1]))
    with pytest.raises(ValueError, match="out of range"):
        _render(v, f, Appearance((Material(),), which + 1))
    with pytest.raises(ValueError, match="opacity"):
        Material(opacity=0.0)
    with pytest.raises(ValueError, match="texture"):
        Material(texture="plaid")


# --- plumbing ---------------------------------------------------------------------------------------------------
def test_cli_render_appearance(tmp_path):
    args = ["render", "corpus:stool:200002", "--views", "2", "--size", "48", "--json"]
    flat = runner.invoke(app, args + ["-o", str(tmp_path / "flat")])
    look = runner.invoke(app, args + ["-o", str(tmp_path / "look"), "--appearance"])
    again = runner.invoke(app, args + ["-o", str(tmp_path / "again"), "--appearance"])
    for r in (flat, look, again):
        assert r.exit_code == 0, r.output
    assert json.loads(look.stdout)["appearance"] is True and json.loads(flat.stdout)["appearance"] is False
    img = {k: np.array(Image.open(tmp_path / k / "render_cond" / "001.png")) for k in ("flat", "look", "again")}
    assert np.array_equal(img["look"], img["again"])
    assert np.array_equal(img["flat"][..., 3], img["look"][..., 3])  # same silhouette
    assert not np.array_equal(img["flat"], img["look"])
    assert (tmp_path / "look" / "render_cond" / "transforms.json").read_text() == \
        (tmp_path / "flat" / "render_cond" / "transforms.json").read_text()
    # a mesh file gets one seeded material
    mesh = tmp_path / "torus.obj"
    trimesh.creation.torus(0.6, 0.25).export(mesh)
    r = runner.invoke(app, ["render", str(mesh), "-o", str(tmp_path / "m"), "--views", "1", "--size", "32", "--appearance"])
    assert r.exit_code == 0, r.output
    tv, tf = trimesh.load(mesh, force="mesh").vertices, trimesh.load(mesh, force="mesh").faces
    assert mesh_appearance(0, tv, tf).materials == mesh_appearance(0, tv, tf).materials
    assert mesh_appearance(0, tv, tf).materials != mesh_appearance(1, tv, tf).materials
