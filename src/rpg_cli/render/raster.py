"""CPU triangle rasteriser: a vectorised torch z-buffer (per-triangle bounding boxes, scatter-min depth).

No GPU, display or Blender. Perspective pinhole camera in OpenCV convention: `w2c` [4, 4] maps world to
camera (x right, y down, z forward), `K` [3, 3] in pixels of the rendered image, and pixel (row i,
column j) is the sample point (u, v) = (j + 0.5, i + 0.5), so a principal point of (W/2, H/2) is the
image centre. Shading is Lambert + ambient, two-sided (a back face is lit as if it faced the camera).

With `appearance=` (`rpg_cli.render.appearance`) the faces get materials instead: procedural 3D
textures, Blinn-Phong gloss, several coloured lights, and transparency composited front to back over
the k front-most fragments of each pixel (depth peeling). Without it the renders are unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import torch

from rpg_cli.checks import check_shape
from rpg_cli.render.appearance import Appearance, shade_fragments

Tensor = torch.Tensor
DEFAULT_COLOR = (0.72, 0.72, 0.72)


@dataclass(frozen=True)
class Light:
    """Directional light + ambient term.

    `direction` [3] points from the surface TOWARDS the light, in world coordinates; None means a
    headlight from the camera's upper left (camera-frame direction (−0.35, −0.5, −1), normalised).
    Pixel colour = albedo · (ambient + diffuse · max(0, n·l)), clipped to [0, 1].
    """

    direction: Optional[Sequence[float]] = None
    ambient: float = 0.35
    diffuse: float = 0.7


@dataclass
class RenderResult:
    """One rendered view (torch tensors, CPU).

    rgba [H, W, 4] uint8 (alpha 255 on the object, 0 elsewhere; RGB 0 where empty);
    depth [H, W] float32: z-depth along the camera's optical axis (OpenCV camera z, NOT the ray
    length), +inf where empty; normal [H, W, 3] float32: unit world-space geometric normal of the
    visible face (as wound; outward for an outward-wound mesh), 0 where empty; mask [H, W] bool;
    face_id [H, W] int64: index of the visible face, −1 where empty.

    With an appearance, depth, normal, mask and face_id are those of the FIRST surface, glass
    included (the mask is the silhouette of the mesh); opaque_depth [H, W] float32 is the camera z of
    the first opaque surface (+inf where the ray meets only glass or nothing). Without one,
    opaque_depth is None.
    """

    rgba: Tensor
    depth: Tensor
    normal: Tensor
    mask: Tensor
    face_id: Tensor
    opaque_depth: Optional[Tensor] = None


def rasterize(
    vertices: Tensor, faces: Tensor, K: Tensor, w2c: Tensor, width: int, height: int,
    near: float = 1e-4, max_fragments: int = 2_000_000,
) -> tuple[Tensor, Tensor]:
    """Z-buffer visibility only: vertices [V, 3], faces [F, 3] -> (depth [H, W] float32, face_id [H, W] int64).

    depth is camera z (+inf where empty), face_id −1 where empty. Faces with a vertex at z ≤ `near`
    are skipped (no clipping). `max_fragments` bounds the memory of one batch of faces.
    """
    H, W = int(height), int(width)
    zbuf = torch.full((H * W,), float("inf"))
    fbuf = torch.full((H * W,), -1, dtype=torch.long)
    for pix, depth, f in _fragment_chunks(vertices, faces, K, w2c, W, H, near, max_fragments):
        zc = torch.full((H * W,), float("inf")).scatter_reduce_(0, pix, depth, "amin")
        win = depth <= zc[pix]
        fc = torch.full((H * W,), -1, dtype=torch.long)
        fc[pix[win]] = f[win]
        better = zc < zbuf
        zbuf = torch.where(better, zc, zbuf)
        fbuf = torch.where(better, fc, fbuf)
    return zbuf.reshape(H, W), fbuf.reshape(H, W)


def rasterize_fragments(
    vertices: Tensor, faces: Tensor, K: Tensor, w2c: Tensor, width: int, height: int,
    near: float = 1e-4, max_fragments: int = 2_000_000,
) -> tuple[Tensor, Tensor, Tensor]:
    """Every fragment, not just the nearest: -> (pixel index i·W + j [M] int64, camera z [M] float32,
    face [M] int64), in no particular order; same sampling rule and skipping as `rasterize`."""
    chunks = list(_fragment_chunks(vertices, faces, K, w2c, int(width), int(height), near, max_fragments))
    if not chunks:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0), torch.zeros(0, dtype=torch.long)
    return tuple(torch.cat([c[k] for c in chunks]) for k in range(3))


def peel_layers(pix: Tensor, depth: Tensor, face: Tensor, k: int, merge_rel: float = 1e-5) -> tuple[Tensor, ...]:
    """Depth peeling of fragments (see `rasterize_fragments`): the k front-most fragments of each pixel.

    Returns (pix, depth, face, rank) sorted by pixel, then depth; rank 0 is the nearest. Fragments of
    one pixel closer than `merge_rel`·depth behind the previous one count once (a pixel centre on an
    edge shared by two faces is one surface, not two layers).
    """
    order = torch.argsort(depth, stable=True)
    order = order[torch.argsort(pix[order], stable=True)]
    pix, depth, face = pix[order], depth[order], face[order]
    if pix.numel() > 1:
        same = pix[1:] == pix[:-1]
        dup = same & (depth[1:] - depth[:-1] <= merge_rel * depth[1:].abs())
        keep = torch.cat([torch.ones(1, dtype=torch.bool), ~dup])
        pix, depth, face = pix[keep], depth[keep], face[keep]
    _, counts = torch.unique_consecutive(pix, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(pix.numel()) - torch.repeat_interleave(starts, counts)
    sel = rank < int(k)
    return pix[sel], depth[sel], face[sel], rank[sel]


def _fragment_chunks(vertices, faces, K, w2c, W: int, H: int, near: float, max_fragments: int):
    """Yield the inside fragments of the faces, batch by batch: (pixel index [N], camera z [N], face [N])."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    vc = vertices @ R.T + t
    z = vc[:, 2]
    zs = z.clamp(min=near)
    u = K[0, 0] * vc[:, 0] / zs + K[0, 1] * vc[:, 1] / zs + K[0, 2]
    v = K[1, 1] * vc[:, 1] / zs + K[1, 2]
    fu, fv, fz = u[faces], v[faces], z[faces]  # [F, 3]
    x0 = torch.ceil(fu.min(1).values - 0.5).clamp(min=0)
    x1 = torch.floor(fu.max(1).values - 0.5).clamp(max=W - 1)
    y0 = torch.ceil(fv.min(1).values - 0.5).clamp(min=0)
    y1 = torch.floor(fv.max(1).values - 0.5).clamp(max=H - 1)
    # Screen-space plane equations per face: b_k(u, v) = A_k·u + B_k·v + C_k (barycentrics) and
    # 1/z(u, v) = Σ_k b_k / z_k, so everything a fragment needs is one gathered row [12] per face.
    x_a, x_b, x_c = fu[:, 0], fu[:, 1], fu[:, 2]
    y_a, y_b, y_c = fv[:, 0], fv[:, 1], fv[:, 2]
    area = (x_b - x_a) * (y_c - y_a) - (y_b - y_a) * (x_c - x_a)
    bw = (x1 - x0 + 1).clamp(min=0)
    bh = (y1 - y0 + 1).clamp(min=0)
    ok = (fz.min(1).values > near) & (area.abs() > 1e-9) & (bw > 0) & (bh > 0)
    fidx = ok.nonzero().squeeze(1)
    if fidx.numel() == 0:
        return
    inv_area = 1.0 / area[fidx]
    # edge k is opposite vertex k: w_k(p) = (x_j − x_i)(p_y − y_i) − (y_j − y_i)(p_x − x_i) for (i, j) = (k+1, k+2)
    rows = []
    for (xi, yi, xj, yj) in ((x_b, y_b, x_c, y_c), (x_c, y_c, x_a, y_a), (x_a, y_a, x_b, y_b)):
        xi, yi, xj, yj = xi[fidx], yi[fidx], xj[fidx], yj[fidx]
        A = -(yj - yi) * inv_area
        B = (xj - xi) * inv_area
        C = ((yj - yi) * xi - (xj - xi) * yi) * inv_area
        rows.append(torch.stack([A, B, C], -1))
    bary = torch.stack(rows, 1)  # [Fv, 3, 3]
    iz = 1.0 / fz[fidx]
    zrow = (bary * iz[:, :, None]).sum(1, keepdim=True)  # [Fv, 1, 3]
    coef = torch.cat([bary, zrow], 1).reshape(-1, 12)
    bx0, by0, bwv = x0[fidx].long(), y0[fidx].long(), bw[fidx].long()
    cnt = bwv * bh[fidx].long()
    ends = torch.cumsum(cnt, 0)
    start = 0
    while start < fidx.numel():
        base = int(ends[start - 1]) if start > 0 else 0
        stop = max(int(torch.searchsorted(ends, base + max_fragments, right=True)), start + 1)
        c = cnt[start:stop]
        n = int(c.sum())
        rep = torch.repeat_interleave(torch.arange(start, stop), c, output_size=n)
        local = torch.arange(n) - (ends[rep] - cnt[rep])
        bwr = bwv[rep]
        qy = torch.div(local, bwr, rounding_mode="floor")
        px = bx0[rep] + (local - qy * bwr)
        py = by0[rep] + qy
        pvec = torch.stack([px.float() + 0.5, py.float() + 0.5, torch.ones(n)], -1)  # [N, 3]
        vals = torch.bmm(coef[rep].view(n, 4, 3), pvec[:, :, None])[:, :, 0]  # [N, 4]: b0, b1, b2, 1/z
        inside = (vals[:, :3] >= 0).all(1)
        sel = inside.nonzero().squeeze(1)
        yield py[sel] * W + px[sel], 1.0 / vals[sel, 3], fidx[rep[sel]]
        start = stop


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals [V, 3] of a mesh [V, 3], [F, 3]."""
    tri = vertices[faces]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), fn.repeat_interleave(3, dim=0))
    return vn / vn.norm(dim=-1, keepdim=True).clamp(min=1e-12)


def _embree():
    """trimesh's embree ray intersector class, or None when `embreex` is not installed."""
    try:
        import embreex  # noqa: F401
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except Exception:  # noqa: BLE001 - any import problem means: use the z-buffer
        return None
    return RayMeshIntersector


def available_backends() -> list[str]:
    """["zbuffer"] plus "embree" when `embreex` imports."""
    return ["zbuffer"] + (["embree"] if _embree() is not None else [])


def _pixel_rays(K: Tensor, w2c: Tensor, W: int, H: int) -> tuple[Tensor, Tensor]:
    """Camera centre [3] and world ray directions [H·W, 3] through pixel centres, scaled so camera z = 1."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    jj, ii = torch.meshgrid(torch.arange(W) + 0.5, torch.arange(H) + 0.5, indexing="xy")
    pix = torch.stack([jj, ii, torch.ones_like(jj)], -1).reshape(-1, 3)
    d_cam = pix @ torch.linalg.inv(K).T
    return -R.T @ t, d_cam @ R


def raycast(intersector, vertices: Tensor, faces: Tensor, K: Tensor, w2c: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """Visibility by embree ray casting (same outputs and conventions as `rasterize`)."""
    import numpy as np

    H, W = int(height), int(width)
    origin, dirs = _pixel_rays(K, w2c, W, H)
    o = np.broadcast_to(origin.numpy().astype(np.float64), (dirs.shape[0], 3))
    fid = torch.from_numpy(intersector.intersects_first(o, dirs.numpy().astype(np.float64)).astype(np.int64))
    depth = torch.full((H * W,), float("inf"))
    hitm = fid >= 0
    if bool(hitm.any()):
        tri = vertices[faces[fid[hitm]]]
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        d = dirs[hitm]
        # ray origin + s·d hits the face plane; d has camera z = 1, so s is the z-depth
        depth[hitm] = ((tri[:, 0] - origin) * n).sum(-1) / (d * n).sum(-1)
    return depth.reshape(H, W), fid.reshape(H, W)


def render_views(
    vertices, faces, Ks, w2cs, width: int, height: int,
    vertex_colors=None, face_colors=None, light: Light = Light(), smooth: bool = True, backend: str = "auto",
    threads: Optional[int] = 1, appearance: Optional[Appearance] = None,
) -> list[RenderResult]:
    """Render one mesh from several cameras: Ks [N, 3, 3], w2cs [N, 4, 4]; see `render_mesh`.

    Per-mesh work (normals, colours, the embree scene) is done once for all views. `threads`: torch
    intra-op threads while rendering (restored afterwards; None keeps the current setting). The work
    is many small vectorised ops, for which 1 thread measured fastest (tools/bench_render.py: 1.7 s vs
    63 s for 24 views at 512² on a loaded 2-core machine).
    """
    if threads is None:
        return _render_views(vertices, faces, Ks, w2cs, width, height, vertex_colors, face_colors, light,
                             smooth, backend, appearance)
    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        return _render_views(vertices, faces, Ks, w2cs, width, height, vertex_colors, face_colors, light,
                             smooth, backend, appearance)
    finally:
        torch.set_num_threads(before)


def _render_views(vertices, faces, Ks, w2cs, width, height, vertex_colors, face_colors, light, smooth,
                  backend, appearance=None) -> list[RenderResult]:
    vertices = torch.as_tensor(vertices, dtype=torch.float32)
    faces = torch.as_tensor(faces, dtype=torch.long)
    Ks = torch.as_tensor(Ks, dtype=torch.float32)
    w2cs = torch.as_tensor(w2cs, dtype=torch.float32)
    check_shape(vertices, "[V, 3]", "vertices")
    check_shape(faces, "[F, 3]", "faces")
    check_shape(Ks, "[N, 3, 3]", "K")
    check_shape(w2cs, "[N, 4, 4]", "w2c")
    if Ks.shape[0] != w2cs.shape[0]:
        raise ValueError(f"K and w2c must hold the same number of views, got {Ks.shape[0]} and {w2cs.shape[0]}")
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[0]):
        raise ValueError(f"faces index vertices out of range [0, {vertices.shape[0]})")
    if backend not in ("auto", "zbuffer", "embree"):
        raise ValueError(f"backend must be auto, zbuffer or embree, got {backend!r}")
    cls = _embree() if backend == "embree" else None
    if backend == "embree" and cls is None:
        raise ValueError("backend 'embree' needs the embreex package (pip install embreex)")
    intersector = None
    if cls is not None and faces.shape[0] > 0:
        import trimesh

        intersector = cls(trimesh.Trimesh(vertices.numpy(), faces.numpy(), process=False))

    vcol = _colors(vertex_colors, vertices.shape[0], "vertex_colors") if vertex_colors is not None else None
    fcol = _colors(face_colors, faces.shape[0], "face_colors") if face_colors is not None else None
    tri_all = vertices[faces]
    fn_all = torch.linalg.cross(tri_all[:, 1] - tri_all[:, 0], tri_all[:, 2] - tri_all[:, 0])
    fn_all = fn_all / fn_all.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    vn = vertex_normals(vertices, faces) if smooth else None
    layered = False
    if appearance is not None:
        appearance = _check_appearance(appearance, vertices, faces)
        layered = appearance.transparent()

    out = []
    H, W = int(height), int(width)
    for K, w2c in zip(Ks, w2cs):
        if layered:  # transparency needs every fragment: always the z-buffer's
            out.append(_render_layered(vertices, faces, K, w2c, W, H, fn_all, vn, appearance))
            continue
        if intersector is not None:
            depth, fid = raycast(intersector, vertices, faces, K, w2c, W, H)
        else:
            depth, fid = rasterize(vertices, faces, K, w2c, W, H)
        if appearance is not None:
            out.append(_shade_opaque(vertices, faces, K, w2c, depth, fid, fn_all, vn, appearance))
        else:
            out.append(_shade(vertices, faces, K, w2c, depth, fid, fn_all, vn, vcol, fcol, light))
    return out


def render_mesh(
    vertices, faces, K, w2c, width: int, height: int,
    vertex_colors=None, face_colors=None, light: Light = Light(), smooth: bool = True, backend: str = "auto",
    threads: Optional[int] = 1, appearance: Optional[Appearance] = None,
) -> RenderResult:
    """Render a triangle mesh on the CPU.

    vertices [V, 3] (world), faces [F, 3], K [3, 3] (pixels), w2c [4, 4] OpenCV camera-from-world,
    vertex_colors [V, 3] or face_colors [F, 3] (RGB in [0, 1]; uint8 is divided by 255) or neither
    (uniform grey). `smooth` shades with interpolated vertex normals (the `normal` output stays the
    face normal). `backend`: "zbuffer" (torch rasteriser; "auto" picks it: fastest by measurement,
    tools/bench_render.py) or "embree" (ray casting through trimesh, needs the optional embreex).
    `appearance` (`rpg_cli.render.appearance.Appearance`): materials, textures, lights and
    transparency instead of the colours and `light` (which it then overrides); with a transparent
    material the z-buffer backend is used whatever `backend` says.
    Inputs may be NumPy or torch; see `RenderResult` for the outputs.
    """
    K = torch.as_tensor(K, dtype=torch.float32)
    w2c = torch.as_tensor(w2c, dtype=torch.float32)
    check_shape(K, "[3, 3]", "K")
    check_shape(w2c, "[4, 4]", "w2c")
    return render_views(vertices, faces, K[None], w2c[None], width, height, vertex_colors, face_colors,
                        light, smooth, backend, threads, appearance)[0]


def _shade(vertices, faces, K, w2c, depth, fid, fn_all, vn, vcol, fcol, light: Light) -> RenderResult:
    """Lambert + ambient shading of the visible faces of one view."""
    H, W = depth.shape
    mask = fid >= 0
    rgba = torch.zeros(H, W, 4, dtype=torch.uint8)
    normal = torch.zeros(H, W, 3)
    if not bool(mask.any()):
        return RenderResult(rgba, depth, normal, mask, fid)
    f = fid[mask]  # [P]
    fn = fn_all[f]
    normal[mask] = fn
    R, t = w2c[:3, :3], w2c[:3, 3]
    ii, jj = mask.nonzero(as_tuple=True)
    pix = torch.stack([jj.float() + 0.5, ii.float() + 0.5, torch.ones(jj.shape[0])], -1)
    hit = (pix @ torch.linalg.inv(K).T * depth[mask][:, None] - t) @ R  # world hit points [P, 3]
    fv = faces[f]
    need_bary = vcol is not None or vn is not None
    bary = _barycentric(hit, vertices[fv]) if need_bary else None
    if vcol is not None:
        albedo = (bary[:, :, None] * vcol[fv]).sum(1)
    elif fcol is not None:
        albedo = fcol[f]
    else:
        albedo = torch.tensor(DEFAULT_COLOR).expand(f.shape[0], 3)
    if vn is not None:
        sn = (bary[:, :, None] * vn[fv]).sum(1)
        sn = sn / sn.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    else:
        sn = fn
    view = (-R.T @ t) - hit  # surface -> camera
    sn = torch.where((sn * view).sum(-1, keepdim=True) < 0, -sn, sn)  # two-sided
    if light.direction is None:
        l_cam = torch.tensor([-0.35, -0.5, -1.0])
        l_dir = R.T @ (l_cam / l_cam.norm())
    else:
        ld = torch.as_tensor(light.direction, dtype=torch.float32)
        l_dir = ld / ld.norm()
    lam = (sn @ l_dir).clamp(min=0)
    shade = (albedo * (light.ambient + light.diffuse * lam)[:, None]).clamp(0, 1)
    px = torch.cat([shade, torch.ones(shade.shape[0], 1)], -1)
    rgba[mask] = (px * 255 + 0.5).to(torch.uint8)
    return RenderResult(rgba, depth, normal, mask, fid)


def _check_appearance(app: Appearance, vertices: Tensor, faces: Tensor) -> Appearance:
    if not isinstance(app, Appearance):
        raise ValueError(f"appearance must be an rpg_cli.render.appearance.Appearance, got {type(app).__name__}")
    check_shape(app.face_material, f"[{faces.shape[0]}]", "appearance.face_material")
    if app.face_material.numel() and (int(app.face_material.min()) < 0
                                      or int(app.face_material.max()) >= len(app.materials)):
        raise ValueError(f"appearance.face_material indexes materials out of range [0, {len(app.materials)})")
    if app.tex_coords is not None:
        check_shape(app.tex_coords, f"[{vertices.shape[0]}, 3]", "appearance.tex_coords")
    return app


def _material_fragments(vertices, faces, K, w2c, px, py, depth, f, vn, app: Appearance):
    """Shade fragments at pixels (px, py) [M] with camera z `depth` [M] on faces f [M]:
    -> (diffuse [M, 3], specular [M, 3], alpha [M]) of `shade_fragments`."""
    R, t = w2c[:3, :3], w2c[:3, 3]
    pix = torch.stack([px.float() + 0.5, py.float() + 0.5, torch.ones(px.shape[0])], -1)
    hit = (pix @ torch.linalg.inv(K).T * depth[:, None] - t) @ R  # world hit points [M, 3]
    fv = faces[f]
    bary = _barycentric(hit, vertices[fv])
    tex = app.tex_coords if app.tex_coords is not None else vertices
    uvw = (bary[:, :, None] * tex[fv]).sum(1)
    tri = vertices[fv]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn = fn / fn.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    if vn is not None:
        sn = (bary[:, :, None] * vn[fv]).sum(1)
        sn = sn / sn.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    else:
        sn = fn
    view = (-R.T @ t) - hit
    view = view / view.norm(dim=-1, keepdim=True).clamp(min=1e-12)
    sn = torch.where((sn * view).sum(-1, keepdim=True) < 0, -sn, sn)  # two-sided
    return shade_fragments(app, app.face_material[f], uvw, sn, view, R)


def _to_rgba(rgb: Tensor, alpha: Tensor) -> Tensor:
    """[P, 3] RGB and [P] alpha in [0, 1] -> [P, 4] uint8 (rounded as the flat path rounds)."""
    px = torch.cat([rgb.clamp(0, 1), alpha.clamp(0, 1)[:, None]], -1)
    return (px * 255 + 0.5).to(torch.uint8)


def _shade_opaque(vertices, faces, K, w2c, depth, fid, fn_all, vn, app: Appearance) -> RenderResult:
    """Material shading of the visible (opaque) faces of one view."""
    H, W = depth.shape
    mask = fid >= 0
    rgba = torch.zeros(H, W, 4, dtype=torch.uint8)
    normal = torch.zeros(H, W, 3)
    if bool(mask.any()):
        f = fid[mask]
        normal[mask] = fn_all[f]
        ii, jj = mask.nonzero(as_tuple=True)
        diffuse, spec, _ = _material_fragments(vertices, faces, K, w2c, jj, ii, depth[mask], f, vn, app)
        rgba[mask] = _to_rgba(diffuse + spec, torch.ones(f.shape[0]))
    return RenderResult(rgba, depth, normal, mask, fid, opaque_depth=depth.clone())


def _render_layered(vertices, faces, K, w2c, W: int, H: int, fn_all, vn, app: Appearance) -> RenderResult:
    """One view with transparency: depth-peel the k front-most fragments of each pixel, drop those
    behind the first opaque one, shade the rest and composite them front to back."""
    HW = H * W
    pix, z, fc = rasterize_fragments(vertices, faces, K, w2c, W, H)
    opaque_mat = torch.tensor([m.opacity >= 1.0 for m in app.materials])
    opq = opaque_mat[app.face_material[fc]]
    opaque_depth = torch.full((HW,), float("inf")).scatter_reduce_(0, pix[opq], z[opq], "amin")
    k = int(app.layers)
    pix, z, fc, rank = peel_layers(pix, z, fc, k)
    opq = opaque_mat[app.face_material[fc]]
    first_opaque = torch.full((HW,), k, dtype=torch.long).scatter_reduce_(0, pix[opq], rank[opq], "amin")
    keep = rank <= first_opaque[pix]
    pix, z, fc, rank = pix[keep], z[keep], fc[keep], rank[keep]

    front = rank == 0
    depth = torch.full((HW,), float("inf"))
    fid = torch.full((HW,), -1, dtype=torch.long)
    depth[pix[front]] = z[front]
    fid[pix[front]] = fc[front]
    mask = fid >= 0
    normal = torch.zeros(HW, 3)
    normal[mask] = fn_all[fid[mask]]
    rgba = torch.zeros(HW, 4, dtype=torch.uint8)
    if pix.numel():
        diffuse, spec, alpha = _material_fragments(vertices, faces, K, w2c, pix % W, pix // W, z, fc, vn, app)
        prem = alpha[:, None] * diffuse + spec
        T = torch.ones(HW)
        C = torch.zeros(HW, 3)
        for r in range(k):  # front to back; each pixel holds at most one fragment of each rank
            sel = (rank == r).nonzero().squeeze(1)
            if sel.numel() == 0:
                break
            p = pix[sel]
            C[p] += T[p, None] * prem[sel]
            T[p] = T[p] * (1.0 - alpha[sel])
        C, T = C[mask], T[mask]
        if app.backdrop is not None:
            rgb = C + T[:, None] * torch.tensor(app.backdrop, dtype=torch.float32)
            a = torch.ones(C.shape[0])
        else:
            a = 1.0 - T
            rgb = C / a.clamp(min=1e-12)[:, None]
        rgba[mask] = _to_rgba(rgb, a)
        rgba[mask & (rgba[:, 3] == 0)] = 0  # fully clear: store RGB 0 as on empty pixels
    return RenderResult(rgba.reshape(H, W, 4), depth.reshape(H, W), normal.reshape(H, W, 3), mask.reshape(H, W),
                        fid.reshape(H, W), opaque_depth=opaque_depth.reshape(H, W))


def _barycentric(p: Tensor, tri: Tensor) -> Tensor:
    """Barycentric coordinates [P, 3] of points p [P, 3] in triangles tri [P, 3, 3] (clamped, summing to 1)."""
    e0, e1, d = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], p - tri[:, 0]
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    d20, d21 = (d * e0).sum(-1), (d * e1).sum(-1)
    den = (d00 * d11 - d01 * d01).clamp(min=1e-20)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    b = torch.stack([1 - b1 - b2, b1, b2], -1).clamp(0, 1)
    return b / b.sum(-1, keepdim=True).clamp(min=1e-12)


def _colors(c, n: int, name: str) -> Tensor:
    c = torch.as_tensor(c)
    if c.dtype == torch.uint8:
        c = c.float() / 255.0
    c = c.float()[:, :3]
    check_shape(c, f"[{n}, 3]", name)
    return c
