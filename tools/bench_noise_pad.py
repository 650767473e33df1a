"""Noise-Pad taken apart: which of the generated latent's tokens carry the shape, and which spoil it?

For every `<object>/render_cond/` of a dataset folder, the pipeline runs up to `denoise` on `--views` with the
GT visible surface (`--gt-points`, so the cloud is exact and in the GT frame) and `--init` (pad by default:
the first T/2 tokens are the inverted encoding of the cloud, the rest pure noise). Each latent below is then
decoded at `--resolution` (hierarchical, marching cubes, floaters removed) and scored against the GT surface
with no alignment (CD-L1 as `rpg eval --no-align`, 50,000 samples each):

    z_data        the encoded cloud (T/2 tokens), what inversion starts from: the VAE's ceiling here
    final         the denoised latent, all T tokens: what the pipeline extracts
    head          its first T/2 tokens alone (where the inverted ones went)
    tail          its last T/2 tokens alone (where the pure noise went)
    z_data+tail   the encoded cloud with the generated tail: the final with a perfect head

and `head_drift` = |head − z_data| / |z_data| (0 when denoising returns the inverted tokens to the data). With
`--init inv --tokens T/2` the roundtrip of T/2 tokens alone is measured (the head is the whole latent).

Usage: python tools/bench_noise_pad.py DATASET [--weights DIR] [--init pad] [--tokens T] [--guidance W] [--steps 50]
           [--views 9,18,19,20] [--resolution 96] [--count N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from rpg_cli.mesh.marching import EmptySurfaceError, extract_mesh, remove_floaters
from rpg_cli.mesh.volume import decode_hierarchical
from rpg_cli.metrics import evaluate_points, sample_surface
from rpg_cli.pipeline import RunParams, run_pipeline
from rpg_cli.views import parse_views

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_recon import canonical_gt  # noqa: E402  (tools/ is not a package)

PARTS = ("z_data", "final", "head", "tail", "z_data+tail")


def latent_cd(model, z: torch.Tensor, gt: np.ndarray, resolution: int) -> float:
    """DiT-space latent `[T, C]` -> CD-L1 of its decoded mesh against `gt` (NaN for no tokens or no surface)."""
    if z.shape[0] == 0:
        return float("nan")
    with torch.no_grad():
        tokens = model.vae.decode((z / float(model.scale_factor))[None])
    vol = decode_hierarchical(model.vae.sdf_fn(tokens), resolution, bounds=1.01, band=None)
    try:
        v, f = extract_mesh(vol.grid, bounds=1.01)
    except EmptySurfaceError:
        return float("nan")
    v, f = remove_floaters(v, f, keep=0.02)
    pts, _ = sample_surface(v.numpy(), f.numpy(), n=50_000, seed=0)
    return float(evaluate_points(pts, gt, tau=0.1)["chamfer_l1"])


def bench_object(rc: Path, a, model) -> dict[str, float]:
    files = sorted(p for p in rc.iterdir() if p.suffix.lower() == ".png")
    ids = parse_views(a.views, len(files))
    _, gt = canonical_gt(rc, files, ids)
    p = RunParams(images=tuple(str(files[i]) for i in ids), view_ids=tuple(ids), gt_points=str(rc / "mesh.ply"),
                  init=a.init, tokens=a.tokens, guidance=a.guidance, steps=a.steps,
                  **({"weights": a.weights} if a.weights else {}))
    with tempfile.TemporaryDirectory() as tmp:
        art = run_pipeline(p, Path(tmp) / "w", until="denoise").artifacts
    z_data = torch.from_numpy(np.asarray(art["encode"]["z_data"], np.float32))
    final = torch.from_numpy(np.asarray(art["denoise"]["z_data"], np.float32))
    q = z_data.shape[0]
    parts = {"z_data": z_data, "final": final, "head": final[:q], "tail": final[q:],
             "z_data+tail": torch.cat([z_data, final[q:]])}
    row = {k: latent_cd(model, z, gt, a.resolution) for k, z in parts.items()}
    row["head_drift"] = float((final[:q] - z_data).norm() / z_data.norm())
    row["tokens"] = [q, int(final.shape[0])]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--weights", default=None, help="a shape-model folder (default: the shipped rpg-tiny)")
    ap.add_argument("--init", default="pad", choices=["pad", "interp", "inv"])
    ap.add_argument("--tokens", type=int, default=None, help="latent tokens T of generation (default the VAE's)")
    ap.add_argument("--guidance", type=float, default=None, help="default: the checkpoint's recommendation")
    ap.add_argument("--steps", type=int, default=50, help="denoising and inversion steps (the pipeline's 50)")
    ap.add_argument("--views", default="9,18,19,20")
    ap.add_argument("--resolution", type=int, default=96)
    ap.add_argument("--count", type=int, default=None, help="the first N objects only")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from rpg_cli.stages.common import StageContext

    model = StageContext(params=RunParams(weights=a.weights)).shape_model()  # the shipped rpg-tiny by default
    rows = {}
    for rc in sorted(a.dataset.glob("*/render_cond"))[: a.count]:
        rows[rc.parent.name] = r = bench_object(rc, a, model)
        print(rc.parent.name, " ".join(f"{k} {r[k]:.3f}" for k in PARTS + ("head_drift",)), flush=True)
    if not rows:
        raise SystemExit(f"{a.dataset}: no */render_cond folders")
    mean = {k: round(float(np.nanmean([r[k] for r in rows.values()])), 4) for k in PARTS + ("head_drift",)}
    print("mean", json.dumps(mean))
    if a.json:
        a.json.write_text(json.dumps({"mean": mean, "objects": rows, "init": a.init, "tokens": a.tokens, "steps": a.steps,
                                      "guidance": a.guidance, "weights": a.weights, "views": a.views}, indent=1))


if __name__ == "__main__":
    main()
