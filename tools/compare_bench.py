"""Paired comparison of two `rpg bench` runs on the same objects: what a mean over objects hides.

Each side is one or more bench output folders (the shards of one run: their `rows.jsonl` are joined). Rows are
paired by (object, configuration); for the pairs both sides scored, prints each side's mean CD-L1 and F@0.1, the
paired mean difference of F (B − A) with its standard error, how many objects B makes better or worse by more than
`--margin`, and per object family (the object name without its trailing `_<seed>`) the mean difference.

Usage: python tools/compare_bench.py A_DIR[,A_DIR2...] B_DIR[,B_DIR2...] [--margin 0.02] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def read_rows(dirs: str) -> dict[tuple[str, str], dict]:
    """(object, configuration) -> row for the rows without an error in `dirs` (comma-separated folders)."""
    rows: dict[tuple[str, str], dict] = {}
    for d in dirs.split(","):
        path = Path(d) / "rows.jsonl"
        if not path.is_file():
            _fail(f"{path}: no such file (expected an `rpg bench -o` folder)")
        for line in path.read_text().splitlines():
            r = json.loads(line)
            if r.get("error") is None and r.get("fscore") is not None:
                rows[(r["object"], r["configuration"])] = r
    return rows


def compare(a: dict, b: dict, margin: float = 0.02) -> dict:
    keys = sorted(set(a) & set(b))
    if not keys:
        _fail("the two runs share no scored (object, configuration)")
    n = len(keys)
    d = [b[k]["fscore"] - a[k]["fscore"] for k in keys]
    mean = sum(d) / n
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n) if n > 1 else 0.0
    fam: dict[str, list[float]] = defaultdict(list)
    for k, x in zip(keys, d):
        fam[k[0].rsplit("_", 1)[0]].append(x)
    return {
        "pairs": n,
        "a": {"chamfer_l1": sum(a[k]["chamfer_l1"] for k in keys) / n, "fscore": sum(a[k]["fscore"] for k in keys) / n},
        "b": {"chamfer_l1": sum(b[k]["chamfer_l1"] for k in keys) / n, "fscore": sum(b[k]["fscore"] for k in keys) / n},
        "df_mean": mean, "df_se": se,
        "better": sum(x > margin for x in d), "worse": sum(x < -margin for x in d),
        "families": dict(sorted(((f, sum(v) / len(v)) for f, v in fam.items()), key=lambda kv: kv[1])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--margin", type=float, default=0.02)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = compare(read_rows(args.a), read_rows(args.b), args.margin)
    if args.json:
        print(json.dumps(res, indent=1))
        return
    print(f"{res['pairs']} pairs: A CD-L1 {res['a']['chamfer_l1']:.4f} F {res['a']['fscore']:.3f} | "
          f"B CD-L1 {res['b']['chamfer_l1']:.4f} F {res['b']['fscore']:.3f}")
    print(f"paired dF (B - A) {res['df_mean']:+.4f} +- {res['df_se']:.4f} (s.e.); B better by > {args.margin}: "
          f"{res['better']}, worse: {res['worse']}")
    print("per family: " + " ".join(f"{f} {v:+.2f}" for f, v in res["families"].items()))


if __name__ == "__main__":
    main()
