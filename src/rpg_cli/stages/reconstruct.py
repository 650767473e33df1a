"""2. reconstruct: the visible geometry S in the canonical cube [-1,1]³ with per-point confidence C and
the cameras (method.md §4).

- CA-VGGT (the paper's model, rpg-tiny's): point maps, depth, cameras and confidence already in the
  object-canonical cube.
- VGGT-1B: first-camera frame, arbitrary scale → canonicalised (up from the mean camera up vector,
  bounding box into the cube); with `--align anchor-icp` the cloud is then aligned by scaled ICP to an
  anchor shape generated from the run's random noise on the reference view (best of 4 yaw starts),
  and the cameras follow the cloud.
- `--gt-cameras`: the cameras of `transforms.json` (dataset frame → canonical, §6) replace the
  predicted ones; `--gt-points` (bench upper bound): the GT mesh's visible surface replaces the points.

Points come from depth + cameras (default) or the point head; pixels outside the masks and the
lowest-confidence percentile are dropped. Normals from each view's point map, oriented to its camera.

`--mask-refine` (test-time use of the masks, `rpg_cli.geometry.silhouette`): `cameras` takes each
view's principal point from its crop box (the original image's centre mapped into the cut image,
where the network's encoding has none) and refines every predicted camera (rotation, translation,
focal) so that the points project inside every other view's mask and onto their own pixels (depth
points move with their camera; the reference view stays fixed); `carve` also drops the points that
project outside another view's mask (by > 2 px), unless that would drop more than half of them.
`hull` (`rpg_cli.geometry.silhouette_poses`) does not trust the network's cameras at all: it searches the
upright orbit cameras (looking at the origin, framed as the `bench` protocol frames objects) that make the
masks coherent, the network's cameras being one start, turns them about +Y so the hull stands square to the
axes, and takes each view's points on its rays inside the visual hull of the other masks, where the network's
depth (mapped per view onto the hull) puts them, with confidence from the hull's thickness there (with
`--gt-cameras`: the dataset's cameras, same points).
With one view there is no hull: its camera is framed the same way at `SINGLE_VIEW_ELEVATION_DEG`, and the
points are the two sheets of its mask's inflated solid (`rpg_cli.geometry.inflation`), turned square to the
axes and moved into the cube (bounding box centred, longest side 2; the camera follows), since a photo frames
its object as it likes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from rpg_cli.cache import Artifact, atomic_write_bytes, file_digest
from rpg_cli.errors import InputError
from rpg_cli.geometry.crop import box_affine
from rpg_cli.stages.common import StageContext, StageOutput
from rpg_cli.stages.model_configs import recon_config

HULL_CARVE_MARGIN = 1.0
"""`--mask-refine hull` carves the visual hull with the segment stage's fine silhouette masks, letting a point
project this many reconstruction-input pixels outside another view's mask."""
HULL_SEARCH: dict[str, Any] = {"flip_keep": 0}
"""Keyword arguments of the silhouette camera search (`orbit_pose_candidates`) beyond its defaults."""


def inputs(p) -> tuple[str, ...]:
    return ("segment",) if p.images else ()


def params(p, ctx: StageContext) -> dict[str, Any]:
    if p.cloud is not None:
        own = {"cloud": file_digest(p.cloud), "normalize": p.normalize_cloud, "pca_k": 16}
        if p.cloud_conf:
            own["cloud_conf"] = file_digest(p.cloud_conf)
        if p.gt_cameras:
            own["gt_cameras"] = file_digest(p.gt_cameras)
            own["view_files"] = [Path(f).name for f in p.images]
        return own
    own: dict[str, Any] = {"points_from": p.points_from, "conf_drop_percentile": p.conf_drop_percentile}
    if p.mask_refine not in (None, "none") and not p.gt_points:
        own["mask_refine"] = p.mask_refine
        own["mask_refine_version"] = 1
        if p.mask_refine == "hull":
            from rpg_cli.geometry.silhouette_poses import ASSUMED_FOV_DEG, SOLVER_VERSION

            own["hull"] = {"fov_deg": ASSUMED_FOV_DEG, "solver": SOLVER_VERSION, "carve_margin": HULL_CARVE_MARGIN,
                           "search": dict(HULL_SEARCH)}
            if len(p.images) == 1:
                own["hull"]["inflation"] = {"elevation_deg": SINGLE_VIEW_ELEVATION_DEG, "sheets": SHEET_CONFIDENCE}
                if not p.gt_cameras:
                    own["hull"]["inflation"]["fit"] = "cube"
    if p.gt_points:
        own["gt_points"] = file_digest(p.gt_points)
        own["gt_points_samples"] = 100_000
    else:
        own["kind"] = recon_config(ctx).kind
        own["align"] = p.align
        if p.align == "anchor-icp":
            own.update(anchor_seed=p.seed, anchor_steps=p.steps, anchor_guidance=p.guidance, cond_view=p.cond_view)
    if p.gt_cameras or p.gt_points:
        cams = p.gt_cameras or str(Path(p.images[0]).parent / "transforms.json")
        own["gt_cameras"] = file_digest(cams)
        own["view_files"] = [Path(f).name for f in p.images]
    return own


def weights(p, ctx: StageContext) -> dict[str, str]:
    w = {}
    if p.cloud is not None:
        return w
    if not p.gt_points:
        w["recon"] = ctx.identity("recon")
        w["recon_dtype"] = ctx.dtype("recon")
    if p.align == "anchor-icp" and not p.gt_points:
        w["shape"] = ctx.identity("shape")
        w["shape_dtype"] = ctx.dtype("shape")
    return w


def original_intrinsics(K_recon, boxes, recon_size: tuple[int, int]) -> torch.Tensor:
    """Intrinsics in the reconstruction input's pixels `K_recon [S, 3, 3]` -> the same cameras in the
    pixels of the original image files `[S, 3, 3]`, through the crop boxes `[S, 4]` (original pixels)
    and the input size `(H, W)`."""
    H, W = (int(x) for x in recon_size)
    K = torch.as_tensor(np.asarray(K_recon), dtype=torch.float64)
    return torch.stack([torch.linalg.inv(box_affine(b, W, H)) @ K[i] for i, b in enumerate(np.asarray(boxes))])


def _to44(w2c: torch.Tensor) -> torch.Tensor:
    if w2c.shape[-2:] == (4, 4):
        return w2c
    bottom = torch.zeros(*w2c.shape[:-2], 1, 4, dtype=w2c.dtype)
    bottom[..., 0, 3] = 1
    return torch.cat([w2c, bottom], dim=-2)


def _gt_cameras(p, seg: Artifact) -> tuple[torch.Tensor, torch.Tensor]:
    """Canonical-frame w2c [V,4,4] and recon-image intrinsics [V,3,3] from the dataset's transforms.json."""
    from rpg_cli.geometry.cameras import dataset_cameras_to_canonical, load_transforms

    path = p.gt_cameras or str(Path(p.images[0]).parent / "transforms.json")
    cams = load_transforms(path)
    by_name = {Path(f).name: i for i, f in enumerate(cams.files)}
    idx = []
    for f in p.images:
        name = Path(f).name
        if name not in by_name:
            raise InputError(f"{path}: has no frame for image {name}")
        idx.append(by_name[name])
    w2c = cams.w2c[idx].double()
    K = cams.intrinsics[idx].double()
    w2c_can, _ = dataset_cameras_to_canonical(w2c, ref_index=0)
    boxes = seg["recon_boxes"]
    H, W = seg["recon_images"].shape[-2:]
    K_recon = torch.stack([box_affine(boxes[i], W, H) @ K[i] for i in range(len(idx))])
    return _to44(w2c_can.double()), K_recon


def run(ctx: StageContext, inputs: Mapping[str, Artifact], params: Mapping[str, Any]) -> StageOutput:
    p = ctx.params
    if p.cloud is not None:
        return _run_cloud(ctx, inputs.get("segment"), params)
    seg = inputs["segment"]
    if p.gt_points:
        return _run_gt_points(ctx, seg, params)
    from rpg_cli.geometry.normals import point_map_normals
    from rpg_cli.geometry.unproject import depth_to_world_points, select_points
    from rpg_cli.models.vggt.pose_enc import pose_encoding_to_extri_intri

    images = torch.from_numpy(np.asarray(seg["recon_images"], np.float32))
    masks = torch.from_numpy(np.asarray(seg["recon_masks"], bool))
    V, _, H, W = images.shape
    with torch.no_grad():  # no local name for the model: `--align anchor-icp` releases it before the DiT loads
        out = ctx.recon_model()(images.to(ctx.device))
    pose = out["pose_enc"].float().cpu()
    # a degenerate field of view (≤ 0 or NaN from an untrained/poor model) would make every ray
    # undefined: clamp it to [5°, 150°] (the pose encoding's last two entries are FoV_h, FoV_w)
    pose[..., 7:] = torch.nan_to_num(pose[..., 7:], nan=0.87).clamp(np.deg2rad(5.0), np.deg2rad(150.0))
    extr, intr = pose_encoding_to_extri_intri(pose, (H, W))
    w2c, K = _to44(extr[0].double()), intr[0].double()
    depth = out["depth"][0, ..., 0].float().cpu()
    depth_conf = out["depth_conf"][0].float().cpu()
    refine = params.get("mask_refine", "none")
    if refine != "none":
        K = _crop_principal_points(K, seg, H, W)
    refine_meta: dict[str, Any] = {}
    keep_masks = masks
    if refine == "hull" and V > 1:  # cameras from the silhouettes, points from the visual hull
        w2c, K, world, conf_map, keep_masks, refine_meta = _hull_reconstruction(p, seg, masks, w2c, depth)
    elif refine == "hull":  # one view: the framed camera, points on its mask's inflated solid
        w2c, K, world, conf_map, keep_masks, refine_meta = _inflated_reconstruction(p, seg, masks)
    elif params["points_from"] == "depth":
        world = depth_to_world_points(depth, w2c[:, :3].float(), K.float())
        conf_map = depth_conf
    else:
        world = out["world_points"][0].float().cpu()
        conf_map = out["world_points_conf"][0].float().cpu()
    pts, conf, view, pix = select_points(world, conf_map, keep_masks, drop_percentile=params["conf_drop_percentile"])
    sheet = None
    if refine == "hull" and V == 1:  # the two "views" of the point maps are the front and back sheets
        sheet, view = view, torch.zeros_like(view)
    if pts.shape[0] < 16:
        raise InputError(f"{p.images[0]}: the reconstruction kept only {pts.shape[0]} points; check the masks (--masks)")
    pix = pix.long()
    w2c_orient = w2c  # the cameras the normals face (the network's, or the refined ones)
    if p.gt_cameras and refine != "hull":
        w2c, K = _gt_cameras(p, seg)
    elif refine in ("cameras", "carve") and V > 1:
        from rpg_cli.geometry.silhouette import refine_cameras

        attached = params["points_from"] == "depth"
        r = refine_cameras(pts, view, pix, masks, w2c, K, attached=attached)
        w2c, K = r.w2c, r.intrinsics
        w2c_orient = w2c
        if attached:  # the depth points follow their refined cameras
            world = depth_to_world_points(depth, w2c[:, :3].float(), K.float())
            pts = world[view, pix[:, 1], pix[:, 0]]
        refine_meta = {"inside_before": round(r.inside_before, 4), "inside_after": round(r.inside_after, 4),
                       "own_px_before": round(r.own_px_before, 2), "own_px_after": round(r.own_px_after, 2)}
    if refine == "carve" and V > 1:
        from rpg_cli.geometry.silhouette import silhouette_keep

        keep = silhouette_keep(pts, view, masks, w2c, K, margin_px=2.0)
        kept = float(keep.float().mean())
        refine_meta["carve_kept"] = round(kept, 4)
        if kept >= 0.5 and int(keep.sum()) >= 16:
            pts, conf, view, pix = pts[keep], conf[keep], view[keep], pix[keep]
        else:
            refine_meta["carve_skipped"] = True
    if sheet is not None:  # front sheet facing the camera, back sheet away from it
        nrm = torch.zeros_like(pts)
        for side, sign in ((0, 1.0), (1, -1.0)):
            sel = sheet == side
            nrm[sel] = sign * _view_pca_normals(pts[sel], view[sel], w2c)
    elif refine == "hull" and V > 1:  # the hull's point maps end in steps at its edges: normals from neighbours
        nrm = _view_pca_normals(pts, view, w2c)
    else:
        normals_map = point_map_normals(world, w2c_orient.float())
        nrm = normals_map[view, pix[:, 1], pix[:, 0]]
    col = images.permute(0, 2, 3, 1)[view, pix[:, 1], pix[:, 0]]
    similarity = torch.eye(4, dtype=torch.float64)
    if params["kind"] == "vggt":
        from rpg_cli.geometry.canonicalize import canonicalize_vggt

        pts, w2c, S = canonicalize_vggt(pts, w2c)
        similarity = torch.as_tensor(S, dtype=torch.float64) @ similarity
        nrm = _rotate_normals(nrm, similarity)
        if params["align"] == "anchor-icp":
            S2 = _align_to_anchor(ctx, seg, pts, w2c, K)
            pts = _apply(S2, pts)
            nrm = _rotate_normals(nrm, S2)
            w2c = _cameras_follow(w2c, S2)
            similarity = S2 @ similarity
    return StageOutput(
        arrays={
            "points": pts.numpy().astype(np.float32),
            "conf": conf.numpy().astype(np.float32),
            "normals": torch.nn.functional.normalize(nrm, dim=-1).numpy().astype(np.float32),
            "colors": col.numpy().astype(np.float32),
            "view_index": view.numpy().astype(np.int64),
            "w2c": w2c.numpy().astype(np.float64),
            "intrinsics": K.numpy().astype(np.float64),
            "depth": depth.numpy().astype(np.float32),
            "depth_conf": depth_conf.numpy().astype(np.float32),
            "world_points": world.numpy().astype(np.float32),
            "similarity": similarity.numpy(),
        },
        meta={"kind": params["kind"], "points": int(pts.shape[0]), "canonical": "cube", "colors": "images",
              **({"mask_refine": refine_meta} if refine_meta else {})},
    )


def _hull_reconstruction(p, seg: Artifact, masks: torch.Tensor, w2c_net: torch.Tensor, depth_net: torch.Tensor):
    """`--mask-refine hull`: the cameras that make the masks coherent (`solve_orbit_poses`, the network's as
    one start; with `--gt-cameras`, the dataset's), framed as the `bench` protocol frames objects
    (`framing_cameras`), and each view's points on its rays inside the visual hull of the other masks, where
    the network's depth map (`depth_net`, its own cameras), mapped per view onto the hull, puts them, so that
    concavities the silhouettes cannot see survive (`hull_point_maps`, confidence from the hull's thickness);
    solved cameras are then turned about +Y so that the hull stands square to the axes (`axis_aligning_yaw`:
    view 0's azimuth lands in [−45°, 45°])."""
    from rpg_cli.geometry.silhouette_poses import framing_cameras, hull_point_maps, orbit_from_w2c, solve_orbit_poses

    V, H, W = masks.shape
    meta: dict[str, Any] = {}
    fine = torch.from_numpy(np.asarray(seg["silhouette_masks"], bool))  # the same masks, cut finer
    unit = fine.shape[-1] / W
    if p.gt_cameras:
        w2c, K = _gt_cameras(p, seg)
    else:
        K0, dist = framing_cameras(seg["original_sizes"], seg["recon_boxes"], tuple(fine.shape[-2:]))
        az, el, _ = orbit_from_w2c(w2c_net.double())
        sol = solve_orbit_poses(fine, K0, dist, starts=torch.stack([az, el], -1)[None], unit_px=unit,
                                **HULL_SEARCH)
        w2c, K = sol.w2c, sol.K.clone()
        K[:, :2] /= unit  # into the reconstruction input's pixels
        meta = {"coherence_start_px": round(float(sol.start_cost), 3), "coherence_px": round(sol.cost, 3)}
    fits: list[dict] = []
    world, conf, valid = hull_point_maps(masks, w2c, K, depth=depth_net, fits=fits, carve_masks=fine,
                                         carve_margin_px=HULL_CARVE_MARGIN * unit)
    meta["depth_fits"] = fits
    if not p.gt_cameras:  # the silhouettes leave the turn about +Y free: square the hull to the axes
        world, w2c, meta["yaw_deg"] = _square_to_axes(world, valid, w2c)
    meta["hull_pixels"] = round(float(valid.sum()) / max(1, int(masks.sum())), 4)
    if int(valid.sum()) < 16:
        raise InputError(f"{p.images[0]}: the silhouettes have no common visual hull (--mask-refine hull); "
                         "check the masks or use another --mask-refine")
    return w2c, K, world, conf, valid, meta


def _square_to_axes(world: torch.Tensor, valid: torch.Tensor, w2c: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Point maps `[S, H, W, 3]` (valid `[S, H, W]`) and the cameras that see them, turned together about +Y so
    that the points' footprint stands square to the axes (`axis_aligning_yaw`) -> (world, w2c, turn in degrees)."""
    from rpg_cli.geometry.silhouette_poses import axis_aligning_yaw, turn_about_y

    theta = axis_aligning_yaw(world[valid])
    Ry = turn_about_y(theta)
    world = torch.where(valid[..., None], (world.double() @ Ry.T).float(), world)
    w2c = w2c.clone()
    w2c[:, :3, :3] = w2c[:, :3, :3] @ Ry.T
    return world, w2c, round(math.degrees(theta), 2)


def _fit_into_cube(world: torch.Tensor, valid: torch.Tensor, w2c: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
    """Point maps `[V, H, W, 3]` (valid where `valid`) and their cameras moved into the canonical cube: the
    points' bounding box centred at the origin with its longest side 2 (`geometry.icp.normalize_to_cube`, as
    `rpg invert --normalize` does), the cameras following so that every point keeps its pixel.

    For one view only (`_inflated_reconstruction`): its camera is framed for an object whose cube fills the
    view as the `bench` protocol frames it, but a photo frames its object as it likes (the plush of
    `../shared/data/photos` reached y = ±1.5, and the shape model's cube cut it to a band). Several views keep
    the framing: there it is the better estimate of the object's box (measured: fitting the hull's box moved
    `rpg bench ../shared/data/real` from CD 0.151 to 0.168, the hull being inflated where cameras are wrong)."""
    from rpg_cli.geometry.cameras import transform_cameras
    from rpg_cli.geometry.icp import normalize_to_cube

    _, S = normalize_to_cube(world[valid].double().numpy())
    S = torch.from_numpy(S)
    world = torch.where(valid[..., None], (world.double() @ S[:3, :3].T + S[:3, 3]).float(), world)
    w2c = transform_cameras(w2c, S)
    return world, w2c, {"scale": round(float(S[0, 0]), 4), "shift": [round(float(x), 4) for x in S[:3, 3]]}


SINGLE_VIEW_ELEVATION_DEG = 15.0
"""The elevation assumed for a lone view (`--mask-refine hull` with one image): a photograph's usual vantage,
a little above the object (the `bench` protocol draws three quarters of its views above the horizon)."""
SHEET_CONFIDENCE = (1.0, 0.5)
"""Confidence of the inflated solid's front sheet (what the view sees, up to its depth) and back sheet (guessed)."""


def _inflated_reconstruction(p, seg: Artifact, masks: torch.Tensor):
    """`--mask-refine hull` with one view: the camera framed as the `bench` protocol frames objects, looking at
    the origin from azimuth 0 and `SINGLE_VIEW_ELEVATION_DEG` (with `--gt-cameras`, the dataset's), and the
    points of the mask's inflated solid (`rpg_cli.geometry.inflation`) as two point maps (front, back sheet)
    about the plane through the origin; then turned about +Y so that the solid stands square to the axes."""
    from rpg_cli.geometry.inflation import inflate_silhouette
    from rpg_cli.geometry.silhouette_poses import framing_cameras, orbit_w2c

    _, H, W = masks.shape
    if int(masks[0].sum()) < 16:
        raise InputError(f"{p.images[0]}: the mask has fewer than 16 pixels (--mask-refine hull)")
    meta: dict[str, Any] = {"inflated": True}
    if p.gt_cameras:
        w2c, K = _gt_cameras(p, seg)
        depth = float(w2c[0, 2, 3])  # the origin's camera depth
    else:
        K, dist = framing_cameras(seg["original_sizes"], seg["recon_boxes"], (H, W))
        el = torch.tensor([math.radians(SINGLE_VIEW_ELEVATION_DEG)], dtype=torch.float64)
        w2c = orbit_w2c(torch.zeros(1, dtype=torch.float64), el, dist[:1])
        depth = float(dist[0])
    front, back, _ = inflate_silhouette(masks[0], w2c[0], K[0], depth)
    world = torch.stack([front, back])
    valid = torch.stack([masks[0], masks[0]])
    if not p.gt_cameras:
        world, w2c, meta["yaw_deg"] = _square_to_axes(world, valid, w2c)
        world, w2c, meta["cube_fit"] = _fit_into_cube(world, valid, w2c)
    conf = torch.stack([torch.full((H, W), c, dtype=torch.float32) for c in SHEET_CONFIDENCE]) * valid
    return w2c, K, world, conf, valid, meta


def _view_pca_normals(pts: torch.Tensor, view: torch.Tensor, w2c: torch.Tensor, k: int = 16) -> torch.Tensor:
    """Per view, PCA normals of that view's points (k neighbours among them), turned towards its camera."""
    from rpg_cli.geometry.cameras import camera_centers
    from rpg_cli.geometry.normals import pca_normals

    out = torch.zeros_like(pts)
    centers = camera_centers(w2c.double())
    for v in range(w2c.shape[0]):
        sel = view == v
        if int(sel.sum()) < 3:
            continue
        n = pca_normals(pts[sel], k=min(k, int(sel.sum())), orient=None).double()
        c = centers[v]
        flip = ((c - pts[sel].double()) * n).sum(-1) < 0
        out[sel] = torch.where(flip[:, None], -n, n).float()
    return out


def _crop_principal_points(K: torch.Tensor, seg: Artifact, H: int, W: int) -> torch.Tensor:
    """Intrinsics `[V, 3, 3]` with each principal point moved to the original image's centre as the
    view's crop box maps it into the H × W reconstruction input (a photo's principal point is its centre;
    an object crop moves it off the input's centre, which the pose encoding cannot express)."""
    K = K.clone()
    sizes = np.asarray(seg["original_sizes"])
    for i, box in enumerate(np.asarray(seg["recon_boxes"])):
        h0, w0 = (float(x) for x in sizes[i])
        c = box_affine(box, W, H) @ torch.tensor([w0 / 2, h0 / 2, 1.0], dtype=torch.float64)
        K[i, 0, 2], K[i, 1, 2] = c[0].to(K.dtype), c[1].to(K.dtype)
    return K


def _apply(S: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    S = torch.as_tensor(S, dtype=torch.float64)
    return (pts.double() @ S[:3, :3].T + S[:3, 3]).float()


def _rotate_normals(n: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    R = torch.as_tensor(S, dtype=torch.float64)[:3, :3]
    R = R / torch.linalg.det(R).abs() ** (1 / 3)
    return torch.nn.functional.normalize((n.double() @ R.T).float(), dim=-1)


def _cameras_follow(w2c: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    from rpg_cli.geometry.cameras import transform_cameras

    return _to44(torch.as_tensor(transform_cameras(w2c, torch.as_tensor(S, dtype=torch.float64)), dtype=torch.float64))


def _align_to_anchor(ctx: StageContext, seg: Artifact, pts: torch.Tensor, w2c, K) -> torch.Tensor:
    """VGGT + ICP: a single-view sample from the run's noise R on the reference view is the anchor."""
    from rpg_cli.geometry.icp import align_multistart
    from rpg_cli.stages.generation import decode_mesh_points, generate_single_view

    z = generate_single_view(ctx, seg)
    anchor = decode_mesh_points(ctx, z, n=20_000)
    S, _err = align_multistart(pts.numpy(), anchor, yaw_starts=4)
    return torch.as_tensor(np.asarray(S), dtype=torch.float64)


def _run_gt_points(ctx: StageContext, seg: Artifact, params: Mapping[str, Any]) -> StageOutput:
    """The paper's upper bound: area-uniform GT samples visible from ≥ 1 chosen view (first hit within
    1e-3), confidence = number of views that see it; GT cameras (method.md §6)."""
    from rpg_cli.geometry.cameras import DATASET_TO_CANONICAL, canonical_yaw_rotation
    from rpg_cli.io.mesh import load_mesh
    from rpg_cli.metrics.sampling import sample_surface
    from rpg_cli.stages.visibility import visible_counts

    p = ctx.params
    w2c, K = _gt_cameras(p, seg)
    v, f = load_mesh(p.gt_points)
    # dataset mesh.ply: Y-up in [-0.5, 0.5] → canonical ×2, then the reference view's yaw rotation
    v = np.asarray(v, np.float64) * 2.0
    from rpg_cli.geometry.cameras import load_transforms

    cams = load_transforms(p.gt_cameras or str(Path(p.images[0]).parent / "transforms.json"))
    by_name = {Path(fn).name: i for i, fn in enumerate(cams.files)}
    ref = cams.w2c[by_name[Path(p.images[0]).name]].double()
    c0_world = torch.linalg.inv(ref)[:3, 3]
    c0 = (torch.as_tensor(DATASET_TO_CANONICAL, dtype=torch.float64)[:3, :3] @ c0_world)
    R = torch.as_tensor(canonical_yaw_rotation(c0), dtype=torch.float64)
    v = v @ R.numpy().T
    pts, fidx = sample_surface(v, np.asarray(f), n=params["gt_points_samples"], seed=0)
    H, W = seg["recon_images"].shape[-2:]
    counts = visible_counts(v, np.asarray(f), pts, w2c.numpy(), K.numpy(), W, H, tol=1e-3)
    keep = counts > 0
    if keep.sum() < 16:
        raise InputError(f"{p.gt_points}: fewer than 16 GT samples are visible from the chosen views")
    tri = v[np.asarray(f)[fidx[keep]]]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    return StageOutput(
        arrays={
            "points": pts[keep].astype(np.float32),
            "conf": counts[keep].astype(np.float32),
            "normals": nrm.astype(np.float32),
            "colors": np.full((int(keep.sum()), 3), 0.7, np.float32),
            "view_index": np.zeros(int(keep.sum()), np.int64),
            "w2c": w2c.numpy(),
            "intrinsics": K.numpy(),
            "similarity": np.eye(4),
        },
        meta={"kind": "gt-points", "points": int(keep.sum()), "colors": "none"},
    )


def write_cameras_json(path: Path, rec: Artifact, params, seg: Artifact | None = None) -> None:
    """The run's cameras as a `transforms.json` in the dataset convention (Z-up world in [-0.5, 0.5],
    Blender camera-to-world), so the dataset loader reads them back.

    With the segment artifact `seg`, each frame's intrinsics are those of the user's original image
    file, as nerfstudio writes them (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`, pixels; `camera_angle_x`
    follows from `fl_x` and `w`), so a point projects into the photo itself. Without it (no images)
    they are those of the reconstruction input.
    """
    from rpg_cli.geometry.cameras import DATASET_TO_CANONICAL

    w2c = torch.as_tensor(rec["w2c"], dtype=torch.float64)
    K = torch.as_tensor(rec["intrinsics"], dtype=torch.float64)
    if seg is not None:
        recon_hw = tuple(seg["recon_images"].shape[-2:])
        K = original_intrinsics(K, seg["recon_boxes"], recon_hw)
        sizes = [(int(h), int(w)) for h, w in np.asarray(seg["original_sizes"])]
        note = "cameras of this rpg run; intrinsics in the pixels of the original images"
    else:
        hw = tuple(rec["depth"].shape[-2:]) if "depth" in rec else (518, 518)
        sizes = [hw] * len(params.images)
        note = "cameras of this rpg run; intrinsics for the reconstruction input"
    D = torch.as_tensor(DATASET_TO_CANONICAL, dtype=torch.float64)  # dataset world → canonical
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    frames = []
    for i, f in enumerate(params.images):
        # canonical w2c → dataset-world w2c: x_can = D x_world ⇒ w2c_world = w2c_can · D (with scale)
        w2c_world = _to44(w2c[i]) @ D
        s = torch.linalg.norm(w2c_world[:3, :3], dim=1).mean()
        w2c_world[:3, :] = w2c_world[:3, :] / s
        c2w_gl = torch.linalg.inv(w2c_world) @ flip
        H, W = sizes[i]
        fov = 2 * float(torch.atan(W / (2 * K[i, 0, 0])))
        frames.append({
            "file_path": Path(f).name, "camera_angle_x": fov, "transform_matrix": c2w_gl.tolist(),
            "fl_x": float(K[i, 0, 0]), "fl_y": float(K[i, 1, 1]), "cx": float(K[i, 0, 2]), "cy": float(K[i, 1, 2]),
            "w": W, "h": H,
        })
    doc = {"frames": frames, "aabb": [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]], "note": note}
    atomic_write_bytes(Path(path), json.dumps(doc, indent=1).encode())


def _run_cloud(ctx: StageContext, seg: Artifact | None, params: Mapping[str, Any]) -> StageOutput:
    """`rpg invert`: the user's cloud (canonical cube unless `--normalize`), its confidence (PLY
    property or `--conf`, else 1) and normals (from the file, else PCA over 16 neighbours, oriented
    away from the centroid); cameras from a `transforms.json` beside the images, if any."""
    from rpg_cli.geometry.normals import pca_normals
    from rpg_cli.io.pointcloud import load_point_cloud

    p = ctx.params
    pc = load_point_cloud(p.cloud)
    pts = torch.as_tensor(np.asarray(pc.points, np.float32))
    if pts.shape[0] < 16:
        raise InputError(f"{p.cloud}: needs at least 16 points, has {pts.shape[0]}")
    extent = float((pts.max(0).values - pts.min(0).values).max())
    if extent < 1e-6:
        raise InputError(f"{p.cloud}: all {pts.shape[0]} points are at the same position; the cloud has no extent")
    similarity = torch.eye(4, dtype=torch.float64)
    if params["normalize"]:
        from rpg_cli.geometry.icp import normalize_to_cube

        _, S = normalize_to_cube(pts.numpy())
        similarity = torch.as_tensor(np.asarray(S), dtype=torch.float64)
        pts = _apply(similarity, pts)
    elif float(pts.abs().max()) > 1.05:
        raise InputError(f"{p.cloud}: points reach {float(pts.abs().max()):.3g}, outside the canonical cube [-1, 1]; pass --normalize")
    if pc.confidence is not None:
        conf = torch.as_tensor(np.asarray(pc.confidence, np.float32))
    elif p.cloud_conf:
        conf = torch.as_tensor(_load_conf(p.cloud_conf, pts.shape[0]))
    else:
        conf = torch.ones(pts.shape[0])
    if pc.normals is not None:
        nrm = _rotate_normals(torch.as_tensor(np.asarray(pc.normals, np.float32)), similarity)
    else:
        nrm = torch.as_tensor(np.asarray(pca_normals(pts, k=params["pca_k"]), np.float32))
    arrays = {
        "points": pts.numpy().astype(np.float32),
        "conf": conf.numpy().astype(np.float32),
        "normals": torch.nn.functional.normalize(nrm, dim=-1).numpy().astype(np.float32),
        "colors": (np.asarray(pc.colors, np.float32) if pc.colors is not None else np.full((pts.shape[0], 3), 0.7, np.float32)),
        "similarity": similarity.numpy(),
    }
    if seg is not None and p.gt_cameras:
        w2c, K = _gt_cameras(p, seg)
        arrays.update(w2c=w2c.numpy(), intrinsics=K.numpy())
    meta = {"kind": "user-cloud", "points": int(pts.shape[0]), "colors": "file" if pc.colors is not None else "none"}
    return StageOutput(arrays=arrays, meta=meta)


def _load_conf(path: str, n: int) -> np.ndarray:
    try:
        c = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read confidence ({e})") from None
    c = np.asarray(c, np.float32).reshape(-1)
    if c.shape[0] != n:
        raise InputError(f"{path}: confidence has {c.shape[0]} values for {n} points")
    if not np.isfinite(c).all() or (c < 0).any():
        raise InputError(f"{path}: confidence must be finite and non-negative")
    return c
