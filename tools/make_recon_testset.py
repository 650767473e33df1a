"""The reconstruction test set: 100 test-split shapes across the world's families, rendered as `rpg render` does.

Each (family, seed) of TEST_SET (explicit, so the set never changes when families are added) is rendered
exactly as `rpg render corpus:<family>:<seed> --appearance --protocol bench --size 512 --views 24
--seed <seed>` would (the same loader and writer, `rpg_cli.render.write_render_cond`; the camera seed is
the shape's seed, so the objects are seen from different bench cameras) into
`OUT/<family>_<seed>/render_cond/` (000–023.png, transforms.json, mesh.ply): the dataset layout that
`rpg bench OUT` and `tools/bench_recon.py OUT` read. Seeds are in the test split (never trained on) and
differ from the shipped examples' (200001–200004). The set is two rounds of the same 50 families: the first
round (seeds 200101–200150) is the 50-object set the CA-VGGT issue names, the second (seeds 200151–200200,
the same family order) makes the 100 the shape-model issue names; a prefix never changes, so `--count 25`
is always the same 25. A folder already written is skipped, so a killed run resumes; `--count N` renders
the first N.

Usage: python tools/make_recon_testset.py [--out runs/recon_test] [--count 50|100]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

# 50 of the 55 families (stool, bench, sofa, capsule and outline are left out: near-duplicates of
# table, shelf, chair, cylinder and logo), one test-split seed each
FIRST_ROUND: tuple[tuple[str, int], ...] = (
    ("chair", 200101), ("table", 200102), ("shelf", 200103), ("mug", 200104), ("bowl", 200105),
    ("vase", 200106), ("bottle", 200107), ("lamp", 200108), ("rocket", 200109), ("car", 200110),
    ("airplane", 200111), ("box", 200112), ("ellipsoid", 200113), ("cylinder", 200114), ("cone", 200115),
    ("torus", 200116), ("prism", 200117), ("wedge", 200118), ("plate", 200119), ("folded_plate", 200120),
    ("curved_plate", 200121), ("dome", 200122), ("framed_panel", 200123), ("perforated_sheet", 200124),
    ("pole", 200125), ("wireframe", 200126), ("tripod", 200127), ("lattice", 200128), ("revolved", 200129),
    ("spring", 200130), ("knot", 200131), ("pipe", 200132), ("letters", 200133), ("gear", 200134),
    ("logo", 200135), ("fish", 200136), ("whale", 200137), ("quadruped", 200138), ("bird", 200139),
    ("insect", 200140), ("snake", 200141), ("figure", 200142), ("plush", 200143), ("plant", 200144),
    ("tree", 200145), ("fruit", 200146), ("mushroom", 200147), ("assembly_union", 200148),
    ("assembly_mixed", 200149), ("glass_shell", 200150),
)
# the same families in the same order, each with the next unused test seed (200151-200200)
SECOND_ROUND: tuple[tuple[str, int], ...] = tuple((family, seed + len(FIRST_ROUND)) for family, seed in FIRST_ROUND)
TEST_SET: tuple[tuple[str, int], ...] = FIRST_ROUND + SECOND_ROUND


def render_one(family: str, seed: int, out: Path) -> Path:
    """Render one test object into `out/<family>_<seed>/render_cond/` (rpg render's path)."""
    from rpg_cli.cli.cmd_render import load_appearance
    from rpg_cli.render import make_cameras, write_render_cond

    cams = make_cameras("bench", 24, 512, seed)
    v, f, colors, _desc, app = load_appearance(f"corpus:{family}:{seed}", seed)
    return write_render_cond(out / f"{family}_{seed}", v, f, views=24, protocol="bench", size=512, seed=seed,
                             colors=colors, cameras=cams, appearance=app)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "recon_test")
    ap.add_argument("--count", type=int, default=len(FIRST_ROUND),
                    help=f"render the first N of the {len(TEST_SET)} (default: the first round, {len(FIRST_ROUND)})")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    if not 1 <= a.count <= len(TEST_SET):
        ap.error(f"--count: between 1 and {len(TEST_SET)}, got {a.count}")  # usage line, exit 2
    from rpg_cli.corpus import split_of

    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    for family, seed in TEST_SET[: a.count]:
        assert split_of(seed) == "test", (family, seed)
        if (a.out / f"{family}_{seed}" / "render_cond" / "transforms.json").is_file():
            continue
        t = time.perf_counter()
        rc = render_one(family, seed, a.out)
        print(f"{rc}: {time.perf_counter() - t:.1f} s", flush=True)
    print(f"{min(a.count, len(TEST_SET))} objects under {a.out} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
