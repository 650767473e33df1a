"""Long fault-injection run (the short version is `tests/test_faults.py`).

    python tools/fault_inject.py [--kills 20] [--seed 0] [--memory]

1. Failpoint sweep: for every failpoint of the pipeline (each stage's start, inner loop, artifact
   write, rename and save, the output mesh write) one `rpg reconstruct` is SIGKILLed there
   (`$RPG_FAILPOINT`, see `rpg_cli.cache.failpoint`), then resumed.
2. Random kills: `--kills` times, a run on one shared work dir is SIGKILLed at a uniformly random
   moment of its expected duration (any stage, any write); then a last run finishes it.
3. SIGINT at random moments: exit code 130, no temporary file, no output.
Every resume must produce a mesh byte-identical to an uninterrupted run with the same seed, and every
artifact in the work dir must be complete. `--memory` also decodes the extract stage at
`--octree-resolution 384` with a random VAE and reports the peak RSS.

Tiny settings: random small models (tests/conftest.py), views 9,18, 1 step, octree 32.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import REAL, build_random_models  # noqa: E402

from rpg_cli.cache import FORMAT_VERSION, read_artifact  # noqa: E402

OBJ = REAL / "1b81d3db" / "render_cond"
STAGES = ("segment", "reconstruct", "select", "encode", "invert", "modulate", "denoise", "extract")
LOOPS = {"invert", "denoise", "segment"}


def failpoints() -> list[str]:
    pts = []
    for i, s in enumerate(STAGES):
        pts += [f"stage:{s}", f"write:{i:02d}_{s}.*", f"rename:{i:02d}_{s}.*", f"saved:{s}"]
        if s in LOOPS:
            pts.append(f"progress:{s}")
    return pts + ["write:out.ply", "rename:out.ply", "write:last_chain.json", "rename:last_chain.json"]


def args(models, out: Path, wd: Path, octree: int = 32) -> list[str]:
    shape, recon = models
    return [
        sys.executable, "-m", "rpg_cli", "reconstruct", str(OBJ), "-o", str(out), "--work-dir", str(wd),
        "--views", "9,18", "--steps", "1", "--octree-resolution", str(octree), "--seed", "0", "--device", "cpu",
        "--weights", str(shape), "--recon-weights", str(recon), "-q",
    ]


def run(cmd, env_extra=None, kill_after: float | None = None, sig=signal.SIGKILL):
    env = dict(os.environ)
    env.pop("RPG_FAILPOINT", None)
    env.update(env_extra or {})
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if kill_after is not None:
        try:
            p.wait(timeout=kill_after)
        except subprocess.TimeoutExpired:
            p.send_signal(sig)
    out, err = p.communicate(timeout=600)
    return p.returncode, err


def cache_sound(wd: Path) -> str | None:
    for p in wd.glob("*.npz"):
        try:
            a = read_artifact(p)
        except Exception as e:  # noqa: BLE001
            return f"{p.name}: {e}"
        if a.header.get("format_version") != FORMAT_VERSION or p.name.split(".")[1] != a.header["key"][:12]:
            return f"{p.name}: header does not match"
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20, help="random-moment SIGKILLs")
    ap.add_argument("--sigints", type=int, default=4, help="random-moment SIGINTs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-sweep", action="store_true", help="skip the failpoint sweep")
    ap.add_argument("--memory", action="store_true", help="also measure extract at octree 384")
    a = ap.parse_args()
    rng = random.Random(a.seed)
    tmp = Path(tempfile.mkdtemp(prefix="rpg-faults-"))
    injected = survived = 0
    problems: list[str] = []
    try:
        models = build_random_models(tmp / "models")
        t0 = time.perf_counter()
        rc, err = run(args(models, tmp / "ref.ply", tmp / "ref.rpg"))
        t_ref = time.perf_counter() - t0
        if rc != 0:
            print(f"reference run failed ({rc}): {err}")
            return 1
        ref = (tmp / "ref.ply").read_bytes()
        print(f"reference run: {t_ref:.1f} s, mesh {len(ref)} bytes")

        def check(tag: str, out: Path, wd: Path, count: int = 1) -> None:
            """Resume; `count` faults survived when it finishes identical with a sound cache."""
            nonlocal survived
            bad = cache_sound(wd)
            rc, err = run(args(models, out, wd))
            tmps = [p.name for p in list(wd.glob(".*.tmp")) + list(out.parent.glob(".*.tmp"))]
            if rc != 0:
                problems.append(f"{tag}: resume failed ({rc}): {err.strip()[-300:]}")
            elif out.read_bytes() != ref:
                problems.append(f"{tag}: resumed mesh differs")
            elif bad:
                problems.append(f"{tag}: damaged cache after the kill: {bad}")
            elif tmps:
                problems.append(f"{tag}: temporary files left: {tmps}")
            else:
                survived += count

        if not a.no_sweep:
            for i, fp in enumerate(failpoints()):
                d = tmp / f"sweep{i}"
                d.mkdir()
                rc, err = run(args(models, d / "out.ply", d / "w.rpg"), {"RPG_FAILPOINT": f"kill@{fp}"})
                if rc != -signal.SIGKILL:
                    problems.append(f"failpoint {fp}: not reached (rc {rc})")
                    continue
                injected += 1
                check(f"failpoint {fp}", d / "out.ply", d / "w.rpg")
            print(f"failpoint sweep: {len(failpoints())} points")

        d = tmp / "random"
        d.mkdir()
        kills_done = 0
        for k in range(a.kills):
            delay = rng.uniform(0.3, t_ref)
            rc, _ = run(args(models, d / "out.ply", d / "w.rpg"), kill_after=delay)
            if rc == -signal.SIGKILL:
                injected += 1
                kills_done += 1
                bad = cache_sound(d / "w.rpg")
                if bad:
                    problems.append(f"random kill {k} at {delay:.2f} s: {bad}")
            else:  # the run finished first: it must match, then start over from an empty work dir
                if rc != 0 or (d / "out.ply").read_bytes() != ref:
                    problems.append(f"random kill {k}: the run that finished after earlier kills failed or differs (rc {rc})")
                shutil.rmtree(d / "w.rpg", ignore_errors=True)
                (d / "out.ply").unlink(missing_ok=True)
        check("random kills", d / "out.ply", d / "w.rpg", count=kills_done)
        print(f"random kills: {kills_done} of {a.kills} landed before the run finished")

        for k in range(a.sigints):
            d = tmp / f"int{k}"
            d.mkdir()
            delay = rng.uniform(0.5 * t_ref, t_ref)
            rc, err = run(args(models, d / "out.ply", d / "w.rpg"), kill_after=delay, sig=signal.SIGINT)
            if rc == 0:
                continue
            injected += 1
            tmps = list((d / "w.rpg").glob(".*.tmp")) + list(d.glob(".*.tmp"))
            lines = [ln for ln in err.splitlines() if ln.strip()]
            if rc != 130 or "Traceback" in err or len(lines) != 1 or (d / "out.ply").exists() or tmps:
                problems.append(f"sigint {k} at {delay:.2f} s: rc {rc}, {lines[-3:]}, tmps {tmps}")
            else:
                check(f"sigint {k}", d / "out.ply", d / "w.rpg")

        if a.memory:
            d = tmp / "mem"
            d.mkdir()
            shutil.copytree(tmp / "ref.rpg", d / "w.rpg")
            for p in (d / "w.rpg").glob("07_extract.*"):
                p.unlink()
            cmd = ["/usr/bin/time", "-f", "%M", *args(models, d / "out.ply", d / "w.rpg", octree=384)]
            t0 = time.perf_counter()
            rc, err = run(cmd)
            peak = err.strip().splitlines()[-1] if err.strip() else "?"
            print(f"extract at octree 384 (random VAE): rc {rc}, {time.perf_counter() - t0:.1f} s, peak RSS {int(peak) / 1024:.0f} MiB"
                  if peak.isdigit() else f"extract at octree 384: rc {rc}: {err[-300:]}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"faults injected: {injected}; survived (resume finished, identical mesh, sound cache): {survived}")
    for p in problems:
        print("PROBLEM:", p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
