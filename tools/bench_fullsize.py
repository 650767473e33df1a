"""Issue 17's measurement at full size, on the random-weight checkpoints of tools/make_fullsize_checkpoints.py.

    python tools/make_fullsize_checkpoints.py DIR              # once (≈ 12 GB on disk)
    python tools/bench_fullsize.py DIR                         # CPU, bf16: ≈ 10 min with nothing else running
    python tools/bench_fullsize.py DIR --device cuda --dtype fp16 --dit-dtypes fp32,fp16
    python tools/bench_fullsize.py DIR --tiny                  # DIR made with --tiny: every step in seconds

Parts (`--parts`, each in a fresh process so its peak memory is its own):

- run:  `rpg reconstruct examples/chair_200001/render_cond -o OUT/run.<dtype>.glb --weights
        DIR/hunyuan3d-2.1 --recon-weights DIR/VGGT-1B --recon-kind vggt --diffusion single --steps 2
        --octree-resolution 64 --dtype <dtype> --json` under `/usr/bin/time -v` (peak RSS; the child's
        getrusage without it): wall time, per-stage seconds and network evaluations from its JSON, every
        array of every artifact in its work directory checked finite, the mesh's face count.
- dit:  per dtype of `--dit-dtypes`: the shape stack loaded without the VAE (`from_pretrained(load_vae=False)`),
        seconds of `--dit-evals` DiT evaluations at the VAE's token count (4,096), batch 1, with the
        single-view context (1,370 DINO tokens); on CUDA after one untimed warm-up (on the CPU one
        fp32 evaluation takes minutes, so none). Load seconds and peak RSS / VRAM.
- vggt: VGGT-1B in `--dtype`, the forward on the 4 views 9, 18, 19, 20 of the example (518 px, crop).

Prints a table and writes OUT/bench_fullsize.json (OUT: `--out`, default runs/fullsize). Exit 1 when
an artifact is non-finite or the mesh is empty.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "chair_200001" / "render_cond"
VIEWS = (9, 18, 19, 20)


# --------------------------------------------------------------------------------------------- parts (children)


def _peak() -> dict:
    import torch

    out = {"peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 3)}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["peak_vram_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
    return out


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def part_dit(folder: Path, dtype: str, device: str, evals: int) -> dict:
    import torch

    from rpg_cli.models.hunyuan.loader import from_pretrained

    t0 = time.perf_counter()
    m = from_pretrained(folder, device=device, dtype=dtype, load_vae=False)
    load_s = time.perf_counter() - t0
    tokens = int(m.config["vae"]["params"]["num_latents"])
    c = m.conditioner
    ctx_len = (c.image_size // c.patch_size) ** 2 + 1
    g = torch.Generator().manual_seed(0)
    x = torch.randn(1, tokens, m.dit.in_channels, generator=g).to(device)
    ctx = torch.randn(1, ctx_len, m.dit.context_dim, generator=g).to(device)
    t = torch.tensor([0.5], device=device)
    with torch.no_grad():
        if device.startswith("cuda"):
            m.dit(x, t, ctx)
        _sync(device)
        times = []
        for _ in range(evals):
            t1 = time.perf_counter()
            v = m.dit(x, t, ctx)
            _sync(device)
            times.append(time.perf_counter() - t1)
    return {"part": "dit", "dtype": dtype, "tokens": tokens, "context": ctx_len, "load_s": round(load_s, 2),
            "seconds_per_eval": round(min(times), 3), "evals": times, "finite": bool(torch.isfinite(v).all()),
            "params": m.param_counts()["dit"], **_peak()}


def part_vggt(folder: Path, dtype: str, device: str) -> dict:
    import numpy as np
    import torch
    from PIL import Image

    from rpg_cli.models.vggt import from_pretrained, preprocess_images

    t0 = time.perf_counter()
    m = from_pretrained(folder, kind="vggt", device=device, dtype=dtype)
    load_s = time.perf_counter() - t0
    size = int(m.rpg_config.get("image_size", 518))
    imgs = [np.array(Image.open(EXAMPLE / f"{i:03d}.png").convert("RGB")) for i in VIEWS]
    x, _ = preprocess_images(imgs, mode="crop", target_size=size)
    with torch.no_grad():
        _sync(device)
        t1 = time.perf_counter()
        out = m(x.to(device))
        _sync(device)
    fwd = time.perf_counter() - t1
    finite = all(bool(torch.isfinite(out[k]).all()) for k in ("depth", "world_points", "pose_enc"))
    return {"part": "vggt", "dtype": dtype, "views": len(VIEWS), "size": list(x.shape[-2:]), "load_s": round(load_s, 2),
            "forward_s": round(fwd, 3), "finite": finite, "params": sum(p.numel() for p in m.parameters()), **_peak()}


# --------------------------------------------------------------------------------------------- the pipeline run


def _artifacts_finite(work: Path) -> tuple[bool, list[str]]:
    import numpy as np

    bad = []
    for f in sorted(work.glob("*.npz")):
        with np.load(f, allow_pickle=False) as z:
            for k in z.files:
                a = z[k]
                if a.dtype.kind == "f" and not np.isfinite(a).all():
                    bad.append(f"{f.name}:{k}")
    return not bad, bad


def part_run(dir_: Path, dtype: str, device: str, out: Path, steps: int, octree: int) -> dict:
    mesh = out / f"run.{dtype}.glb"
    work = out / f"run.{dtype}.rpg"
    shutil.rmtree(work, ignore_errors=True)
    cmd = [sys.executable, "-m", "rpg_cli", "reconstruct", str(EXAMPLE), "-o", str(mesh), "--work-dir", str(work),
           "--weights", str(dir_ / "hunyuan3d-2.1"), "--recon-weights", str(dir_ / "VGGT-1B"), "--recon-kind", "vggt",
           "--diffusion", "single", "--steps", str(steps), "--octree-resolution", str(octree), "--dtype", dtype,
           "--device", device, "--json", "-q"]
    timed = Path("/usr/bin/time").is_file()
    t0 = time.perf_counter()
    res = subprocess.run((["/usr/bin/time", "-v"] if timed else []) + cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", res.stderr)
    peak_kb = int(m.group(1)) if m else resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    finite, bad = _artifacts_finite(work)
    import numpy as np

    faces = 0
    for f in work.glob("*_extract.*.npz"):
        with np.load(f) as z:
            faces = int(z["faces"].shape[0])
    return {"part": "run", "dtype": dtype, "wall_s": round(wall, 1), "peak_rss_gb": round(peak_kb / 2**20, 3),
            "stages": {**{s["stage"]: {"seconds": s["seconds"], "nfe": s["nfe"]} for s in summary["stages"]},
                       **({"color": {"seconds": summary["color"]["seconds"], "nfe": 0}}
                          if isinstance(summary.get("color"), dict) and "seconds" in summary["color"] else {})},
            "seconds_total": summary.get("seconds_total"),
            "dtypes": summary.get("dtypes"), "finite": finite, "non_finite": bad, "faces": faces,
            "command": " ".join(cmd)}


# --------------------------------------------------------------------------------------------- driver


def _child(args: list[str]) -> dict:
    res = subprocess.run([sys.executable, __file__, "--_child", *args], capture_output=True, text=True, cwd=ROOT)
    if res.returncode != 0:
        raise SystemExit(f"child {' '.join(args)} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path, nargs="?", help="the folder written by tools/make_fullsize_checkpoints.py")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="bf16", help="dtype of the run and the VGGT forward")
    ap.add_argument("--dit-dtypes", default="fp32,bf16")
    ap.add_argument("--dit-evals", type=int, default=1)
    ap.add_argument("--parts", default="run,dit,vggt")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--octree-resolution", type=int, default=64)
    ap.add_argument("--tiny", action="store_true", help="DIR holds the --tiny checkpoints (a dry run in seconds)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "fullsize")
    ap.add_argument("--_child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        kind, folder, dtype, device, *rest = args._child
        r = part_dit(Path(folder), dtype, device, int(rest[0])) if kind == "dit" else part_vggt(Path(folder), dtype, device)
        print(json.dumps(r))
        return 0
    if args.dir is None:
        ap.error("DIR: the folder written by tools/make_fullsize_checkpoints.py")
    args.out.mkdir(parents=True, exist_ok=True)
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    results = []
    print(f"{'tiny' if args.tiny else 'full-size'} checkpoints in {args.dir}; device {args.device}; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}", flush=True)
    if "run" in parts:
        r = part_run(args.dir, args.dtype, args.device, args.out, args.steps, args.octree_resolution)
        results.append(r)
        st = ", ".join(f"{k} {v['seconds']:.1f}s" for k, v in r["stages"].items())
        print(f"run {r['dtype']}: {r['wall_s']:.1f} s wall, peak RSS {r['peak_rss_gb']:.2f} GB, "
              f"{r['faces']} faces, finite {r['finite']}\n  {st}", flush=True)
    if "dit" in parts:
        for dt in [d.strip() for d in args.dit_dtypes.split(",") if d.strip()]:
            r = _child(["dit", str(args.dir / "hunyuan3d-2.1"), dt, args.device, str(args.dit_evals)])
            results.append(r)
            print(f"dit {dt}: {r['seconds_per_eval']:.2f} s per evaluation at {r['tokens']} tokens "
                  f"(context {r['context']}), load {r['load_s']:.1f} s, peak RSS {r['peak_rss_gb']:.2f} GB"
                  + (f", VRAM {r['peak_vram_gb']:.2f} GB" if "peak_vram_gb" in r else ""), flush=True)
    if "vggt" in parts:
        r = _child(["vggt", str(args.dir / "VGGT-1B"), args.dtype, args.device])
        results.append(r)
        print(f"vggt {r['dtype']}: forward on {r['views']} views {r['size']} {r['forward_s']:.2f} s, load "
              f"{r['load_s']:.1f} s, peak RSS {r['peak_rss_gb']:.2f} GB"
              + (f", VRAM {r['peak_vram_gb']:.2f} GB" if "peak_vram_gb" in r else ""), flush=True)
    (args.out / "bench_fullsize.json").write_text(json.dumps(results, indent=1))
    ok = all(r.get("finite", True) for r in results) and all(r.get("faces", 1) > 0 for r in results)
    print(f"wrote {args.out / 'bench_fullsize.json'}; " + ("all finite" if ok else "NON-FINITE OR EMPTY RESULTS"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
