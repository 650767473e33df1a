"""`rpg bench`: outputs, resume, shards + merge, shared early stages of the ablation rows, failed rows,
exit codes. Small random-weight models (`random_models`), 2 objects of ../shared/data/real, tiny settings."""

from __future__ import annotations

import csv
import importlib.util
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import REAL
from rpg_cli import bench as B
from rpg_cli.cli.app import app

runner = CliRunner()
OBJECTS = ("00a4cff3", "1b81d3db")
TINY = ["--views", "9,18", "--steps", "1", "--octree-resolution", "32", "--samples", "2000", "--tile-size", "48",
        "--device", "cpu"]


def _dataset(root: Path) -> Path:
    ds = root / "ds"
    for name in OBJECTS:
        src = REAL / name / "render_cond"
        if not (src / "mesh.ply").is_file():
            pytest.skip(f"{src}: shared dataset object not available")
        (ds / name).mkdir(parents=True)
        (ds / name / "render_cond").symlink_to(src, target_is_directory=True)
    return ds


def _bench(ds, out, models, *extra):
    shape, recon = models
    args = ["bench", str(ds), "-o", str(out), "--weights", str(shape), "--recon-weights", str(recon), *TINY,
            *map(str, extra), "--json"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stdout  # exactly one JSON object on stdout
    return json.loads(lines[0])


def _rows(out: Path) -> list[dict]:
    return [json.loads(ln) for ln in (out / "rows.jsonl").read_text().splitlines() if ln.strip()]


def _tree(path: Path) -> dict[str, float]:
    return {str(p.relative_to(path)): p.stat().st_mtime_ns for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def run(tmp_path_factory, random_models):
    """One bench on two objects with two configurations (inv, pad), fresh work root."""
    root = tmp_path_factory.mktemp("bench")
    ds = _dataset(root)
    out = root / "out"
    summary = _bench(ds, out, random_models, "--init", "inv,pad", "--work-root", root / "work")
    return {"root": root, "ds": ds, "out": out, "work": root / "work", "summary": summary, "models": random_models}


def test_writes_all_outputs(run):
    out, s = run["out"], run["summary"]
    for name in ("rows.csv", "rows.jsonl", "table.md", "grid.png", "bench.json"):
        assert (out / name).is_file(), name
    assert s["computed"] == 4 and s["skipped"] == 0 and s["rows"] == 4
    assert s["objects"] == list(OBJECTS)
    assert [e["configuration"] for e in s["table"]] == ["inv", "pad"]
    rows = _rows(out)
    assert sorted((r["object"], r["configuration"]) for r in rows) == sorted(
        (o, c) for o in OBJECTS for c in ("inv", "pad")
    )
    for r in rows:
        assert r["status"] in ("ok", "failed")
        assert r["params"]["init"] == r["configuration"] and r["params"]["views"] == [9, 18]
        assert r["key"] == f"{r['object']}/{r['configuration']}/{r['param_hash']}"
        assert set(r["stages"]) == {"segment", "reconstruct", "select", "encode", "invert", "modulate", "denoise",
                                    "extract"} or r["status"] == "failed"
        if r["status"] == "ok":  # a random-weight model may decode no surface: then a failed row, metrics null
            assert 0 <= r["fscore"] <= 1 and r["chamfer_l1"] > 0
            assert r["chamfer_l1_sum"] == pytest.approx(2 * r["chamfer_l1"])
            assert (out / r["mesh"]).is_file() and (out / r["tile"]).is_file()
        else:
            assert r["error"] and r["chamfer_l1"] is None and r["fscore"] is None
    # the table's numbers are the means of the rows
    for e in s["table"]:
        ok = [r for r in rows if r["configuration"] == e["configuration"] and r["status"] == "ok"]
        assert e["count"] == len(ok) and e["failed"] == 2 - len(ok)
        if ok:
            assert e["chamfer_l1"] == pytest.approx(sum(r["chamfer_l1"] for r in ok) / len(ok))
    table = (out / "table.md").read_text()
    assert "| configuration | CD ↓ | F@0.1 ↑ | objects | failed |" in table
    assert "+ noise inversion (`inv`)" in table and "+ Noise-Pad (`pad`)" in table
    with open(out / "rows.csv") as fh:
        csv_rows = list(csv.DictReader(fh))
    assert len(csv_rows) == 4 and {"chamfer_l1", "fscore", "reconstruct_seconds", "invert_cached"} <= set(csv_rows[0])
    from PIL import Image

    with Image.open(out / "grid.png") as im:  # label column + 2 configurations × 48 px, header + 2 objects
        assert im.size == (120 + 2 * 48, 24 + 2 * 48)


def test_two_inits_share_reconstruction(run):
    """Per object: one segment + reconstruct computed, two inversions (T tokens for inv, T/2 for pad)."""
    rows = _rows(run["out"])
    for obj in OBJECTS:
        mine = {r["configuration"]: r for r in rows if r["object"] == obj}
        computed = lambda stage: sum(not r["stages"][stage]["cached"] for r in mine.values())  # noqa: E731
        assert computed("segment") == 1 and computed("reconstruct") == 1
        assert computed("invert") == 2
        assert mine["inv"]["stages"]["reconstruct"]["key"] == mine["pad"]["stages"]["reconstruct"]["key"]
        assert mine["inv"]["stages"]["invert"]["key"] != mine["pad"]["stages"]["invert"]["key"]
        wd = run["work"] / obj
        assert len(list(wd.glob("*_reconstruct.*.npz"))) == 1 and len(list(wd.glob("*_invert.*.npz"))) == 2


def test_rerun_computes_nothing(run):
    before_out = _tree(run["out"])
    before_work = _tree(run["work"])
    rows_before = (run["out"] / "rows.jsonl").read_text()
    s = _bench(run["ds"], run["out"], run["models"], "--init", "inv,pad", "--work-root", run["work"])
    assert s["computed"] == 0 and s["skipped"] == 4
    assert s["table"] == run["summary"]["table"]
    assert (run["out"] / "rows.jsonl").read_text() == rows_before
    assert _tree(run["work"]) == before_work  # no stage artifact written or rewritten
    after = _tree(run["out"])
    assert {k: v for k, v in after.items() if k.startswith(("meshes", "tiles"))} == {
        k: v for k, v in before_out.items() if k.startswith(("meshes", "tiles"))
    }


def test_shards_merge_to_the_unsharded_table(run):
    root = run["root"]
    shard_outs = []
    for i in range(2):
        o = root / f"shard{i}"
        s = _bench(run["ds"], o, run["models"], "--init", "inv,pad", "--work-root", run["work"], "--shard", f"{i}/2")
        assert s["objects"] == [OBJECTS[i]] and s["rows"] == 2
        shard_outs.append(o)
    merged = root / "merged"
    r = runner.invoke(app, ["bench", "--merge", *map(str, shard_outs), "-o", str(merged), "--json"])
    assert r.exit_code == 0, r.output
    m = json.loads(r.stdout.strip())
    assert m["table"] == run["summary"]["table"]
    assert (merged / "table.md").read_text() == (run["out"] / "table.md").read_text()
    ref = {r["key"]: r for r in _rows(run["out"])}
    got = _rows(merged)
    assert [r["key"] for r in got] == [
        k for o in OBJECTS for c in ("inv", "pad") for k in ref if k.startswith(f"{o}/{c}/")
    ]
    for r in got:
        assert {k: r[k] for k in B.METRICS} == {k: ref[r["key"]][k] for k in B.METRICS}
        if r["tile"]:
            assert (merged / r["tile"]).is_file()
    assert (merged / "grid.png").is_file()


def test_four_ablation_rows_share_early_stages(run, tmp_path):
    """random, inv, pad, interp on one object: one reconstruction, two inversions (inv: T, pad+interp: T/2)."""
    s = _bench(run["ds"], tmp_path / "abl", run["models"], "--init", "random,inv,pad,interp",
               "--work-root", tmp_path / "work", "--shard", "0/2")
    assert [e["configuration"] for e in s["table"]] == ["random", "inv", "pad", "interp"]
    rows = {r["configuration"]: r for r in _rows(tmp_path / "abl")}
    assert set(rows) == {"random", "inv", "pad", "interp"}
    st = {c: r["stages"] for c, r in rows.items()}
    # random needs no select/encode/invert; all four share one segment + reconstruct
    assert "invert" not in st["random"] and "encode" not in st["random"]
    assert sum(not s_["reconstruct"]["cached"] for s_ in st.values()) == 1
    assert len({s_["reconstruct"]["key"] for s_ in st.values() if s_["reconstruct"]["key"]}) == 1
    assert sum(not st[c]["invert"]["cached"] for c in ("inv", "pad", "interp")) == 2
    assert st["interp"]["invert"]["cached"] and st["interp"]["invert"]["key"] == st["pad"]["invert"]["key"]
    assert st["interp"]["encode"]["key"] == st["pad"]["encode"]["key"] != st["inv"]["encode"]["key"]
    wd = tmp_path / "work" / OBJECTS[0]
    assert len(list(wd.glob("*_reconstruct.*.npz"))) == 1 and len(list(wd.glob("*_invert.*.npz"))) == 2


def test_failed_row_is_recorded_and_skipped(run, tmp_path, monkeypatch):
    """An extraction without surface is a failed row (error, metrics null); the bench goes on; a rerun
    skips it; --retry-failed runs it again."""
    from rpg_cli.mesh.marching import EmptySurfaceError
    from rpg_cli.pipeline import RunParams

    calls = []

    def empty(params, workdir, until=None, **kw):
        if until == "reconstruct":  # the bench's first pass (every object's reconstruction) runs for real
            return None
        calls.append(params.init)
        raise EmptySurfaceError("the decoded field has no surface at level 0")

    monkeypatch.setattr(B.run, "run_pipeline", empty)  # where run_bench looks it up
    shape, recon = run["models"]
    spec = B.BenchSpec(
        dataset=run["ds"], out=tmp_path / "o", configs=tuple(B.configurations("pad,interp")),
        base=RunParams(steps=1, octree_resolution=32, weights=str(shape), recon_weights=str(recon)),
        views="9,18", samples=100,
    )
    res = B.run_bench(spec)
    assert calls == ["pad", "interp", "pad", "interp"] and res.failed == 4 and res.computed == 4
    for r in _rows(tmp_path / "o"):
        assert r["status"] == "failed" and "no surface" in r["error"] and r["fscore"] is None
    assert all(e["count"] == 0 and e["failed"] == 2 and e["chamfer_l1"] is None for e in res.table)
    assert "| — | — | 0 | 2 |" in (tmp_path / "o" / "table.md").read_text()
    assert B.run_bench(spec).computed == 0 and len(calls) == 4
    from dataclasses import replace

    assert B.run_bench(replace(spec, retry_failed=True)).computed == 4 and len(calls) == 8


@pytest.mark.skipif(
    importlib.util.find_spec("rpg_cli.stages.visibility") is None,
    reason="--gt-points needs rpg_cli/stages/visibility.py (visible_counts), not written yet",
)
def test_gt_points_mode(run, tmp_path):
    s = _bench(run["ds"], tmp_path / "gt", run["models"], "--init", "pad", "--gt-points", "--shard", "0/2",
               "--work-root", tmp_path / "work")
    (row,) = _rows(tmp_path / "gt")
    assert row["params"]["gt_points"] is True and s["rows"] == 1
    assert row["param_hash"] != next(r for r in _rows(run["out"]) if r["key"].startswith(f"{OBJECTS[0]}/pad/"))[
        "param_hash"
    ]


# -- pure helpers and exit codes -----------------------------------------------------------------------


def test_configurations_and_names():
    assert [c.name for c in B.configurations("random,inv,pad,interp")] == ["random", "inv", "pad", "interp"]
    cs = B.configurations("pad,interp", "linear,sigmoid", "0.3,0.5")
    # mapping/c_min only act on interp, c_min only on linear
    assert [(c.name, c.mapping, c.c_min) for c in cs] == [
        ("pad", "linear", 0.3),
        ("interp-linear-c0.3", "linear", 0.3),
        ("interp-linear-c0.5", "linear", 0.5),
        ("interp-sigmoid", "sigmoid", 0.3),
    ]
    assert [c.name for c in B.configurations(" interp , interp")] == ["interp"]
    for bad in ("noise", ""):
        with pytest.raises(B.InputError, match="--init"):
            B.configurations(bad)
    with pytest.raises(B.InputError, match="--mapping"):
        B.configurations("interp", "cubic")
    with pytest.raises(B.InputError, match="--c-min"):
        B.configurations("interp", "linear", "1.5")


def test_shards_partition_the_objects():
    objs = [f"o{i:02d}" for i in range(7)][::-1]
    parts = [B.shard_objects(objs, i, 3) for i in range(3)]
    assert parts[0] == ["o00", "o03", "o06"] and parts[2] == ["o02", "o05"]
    assert sorted(sum(parts, [])) == sorted(objs)
    assert B.parse_shard("2/3") == (2, 3) and B.parse_shard(None) == (0, 1)
    for bad in ("3/3", "-1/2", "1", "a/b", "0/0"):
        with pytest.raises(B.InputError, match="--shard"):
            B.parse_shard(bad)


@pytest.mark.parametrize(
    "args, message",
    [
        (["DS_MISSING"], "no such dataset folder"),
        (["EMPTY"], "no objects found"),
        (["DS", "--shard", "2/2"], "--shard"),
        (["DS", "--init", "inv,noise"], "--init: unknown initialisation 'noise'"),
        (["DS", "--mapping", "cubic"], "--mapping: unknown mapping 'cubic'"),
        (["DS", "--views", "9,99"], "--views"),
        (["--merge"], "--merge"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, args, message):
    ds = tmp_path / "ds" / "obj" / "render_cond"
    ds.mkdir(parents=True)
    for i in range(24):
        (ds / f"{i:03d}.png").write_bytes(b"")
    (ds / "mesh.ply").write_bytes(b"")
    (tmp_path / "empty").mkdir()
    subst = {"DS": str(tmp_path / "ds"), "DS_MISSING": str(tmp_path / "nope"), "EMPTY": str(tmp_path / "empty")}
    r = runner.invoke(app, ["bench", *[subst.get(a, a) for a in args], "-o", str(tmp_path / "out"),
                            "--weights", str(tmp_path), "--recon-weights", str(tmp_path), "--device", "cpu"])
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and message in err[0], r.stderr


def test_bench_e2e_seeds_are_parsed_before_the_reconstruct_options_and_averaged():
    """tools/bench_e2e.py: `--seeds 0,3,6 -- EXTRA` gives the seeds and EXTRA; bad lists are ValueErrors (one line,
    exit 2 in the script); the summary averages mean F, the minima and CD over the seeds."""
    from conftest import load_tool

    e2e = load_tool("bench_e2e")
    assert e2e.split_args([]) == (None, [])
    assert e2e.split_args(["--", "--weights", "W"]) == (None, ["--weights", "W"])
    assert e2e.split_args(["--no-hull-clip"]) == (None, ["--no-hull-clip"])  # the old form: EXTRA without `--`
    assert e2e.split_args(["--seeds", "0,3,6", "--", "--weights", "W"]) == ([0, 3, 6], ["--weights", "W"])
    for bad in (["--seeds"], ["--seeds", "0,x"], ["--seeds", ","], ["--seeds", "0", "--weights", "W"]):
        with pytest.raises(ValueError):
            e2e.split_args(bad)
    # `--help` before `--` is the tool's own (it once ran the benchmark with `--help` passed to reconstruct)
    assert e2e.asks_for_help(["--help"]) and e2e.asks_for_help(["--seeds", "0", "-h"])
    assert not e2e.asks_for_help(["--seeds", "0", "--", "--help"]) and not e2e.asks_for_help([])
    line = e2e.seeds_summary({0: (0.9, 0.8, 0.05), 3: (0.7, 0.4, 0.07)})
    assert line.startswith("over seeds 0,3:") and "mean F 0.800" in line and "min F 0.600" in line
    assert "lowest 0.400" in line and "mean CD 0.0600" in line


def test_bench_invert_cloud_takes_only_complete_objects_and_refuses_a_folder_without_them(tmp_path, capsys):
    """tools/bench_invert_cloud.py scores the objects that have both a surface.npz and a render_cond/mesh.ply (in name
    order, the real dataset's three included); a folder with none, or two folders, is one line and exit 2."""
    from conftest import load_tool

    tool = load_tool("bench_invert_cloud")
    for name, files in {"b": ("surface.npz", "render_cond/mesh.ply"), "a": ("surface.npz", "render_cond/mesh.ply"),
                        "only_cloud": ("surface.npz",), "only_mesh": ("render_cond/mesh.ply",)}.items():
        for f in files:
            (tmp_path / "ds" / name / f).parent.mkdir(parents=True, exist_ok=True)
            (tmp_path / "ds" / name / f).write_bytes(b"")
    assert [p.name for p in tool.dataset_objects(tmp_path / "ds")] == ["a", "b"]
    assert [p.name for p in tool.dataset_objects(REAL)] == sorted(p.name for p in REAL.iterdir() if p.is_dir())
    (tmp_path / "empty").mkdir()
    for argv in ([str(tmp_path / "empty")], [str(tmp_path / "nope")], [str(tmp_path / "ds"), str(tmp_path / "ds")]):
        assert tool.main(argv) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and err[0].startswith("error:"), err
    assert tool.main(["--help"]) == 0 and "Usage:" in capsys.readouterr().out  # the usage, nothing run
