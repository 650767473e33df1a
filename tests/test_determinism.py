"""Determinism and limits: same inputs and seed give the same bytes (mesh, `--json` minus timings,
`rpg invert`'s noise file); a different seed does not; SDF decoding is chunked with bounded memory;
no code path opens a network connection (and the tests' guard against it works)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rpg_cli.cli.app import app

from conftest import REAL

OBJ = REAL / "1b81d3db" / "render_cond"
runner = CliRunner()
TIMING_KEYS = {"seconds", "seconds_total"}


def strip_run_specific(doc, root: Path):
    """`--json` with timings removed and this run's folder replaced by a placeholder."""
    if isinstance(doc, dict):
        return {k: strip_run_specific(v, root) for k, v in doc.items() if k not in TIMING_KEYS}
    if isinstance(doc, list):
        return [strip_run_specific(v, root) for v in doc]
    if isinstance(doc, str):
        return doc.replace(str(root), "<run>")
    return doc


def reconstruct(models, root: Path, seed: int = 0, wd: Path | None = None):
    shape, recon = models
    root.mkdir(parents=True, exist_ok=True)
    out = root / "mesh.ply"
    args = [
        "reconstruct", str(OBJ), "-o", str(out), "--views", "9,18", "--steps", "1", "--octree-resolution", "32",
        "--seed", str(seed), "--device", "cpu", "--weights", str(shape), "--recon-weights", str(recon), "--json",
    ]
    if wd is not None:
        args += ["--work-dir", str(wd)]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return out.read_bytes(), json.loads(res.stdout)


def _no_dns(*a, **k):
    raise AssertionError(f"a DNS lookup was attempted: {a!r}")


@pytest.fixture(scope="module")
def first(random_models, tmp_path_factory):
    """One cold run, with name resolution blocked too (on top of conftest's socket guard)."""
    mp = pytest.MonkeyPatch()
    mp.setattr(socket, "getaddrinfo", _no_dns)
    try:
        root = tmp_path_factory.mktemp("det") / "a"
        return root, *reconstruct(random_models, root)
    finally:
        mp.undo()


def test_same_seed_same_bytes_and_json(random_models, first, tmp_path):
    root_a, mesh_a, doc_a = first
    root_b = tmp_path / "b"
    mesh_b, doc_b = reconstruct(random_models, root_b)
    assert len(mesh_a) > 1000 and mesh_a == mesh_b
    assert doc_a["cache_hits"] == doc_b["cache_hits"] == 0
    assert strip_run_specific(doc_a, root_a) == strip_run_specific(doc_b, root_b)
    assert [s["key"] for s in doc_a["stages"]] == [s["key"] for s in doc_b["stages"]]
    # every artifact holds the same arrays (headers differ only in timings)
    from rpg_cli.cache import read_artifact

    for pa in sorted((root_a / "mesh.rpg").glob("*.npz")):
        a, b = read_artifact(pa), read_artifact(root_b / "mesh.rpg" / pa.name)
        assert sorted(a.arrays) == sorted(b.arrays)
        for k in a.arrays:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{pa.name}:{k}")
        ha, hb = dict(a.header), dict(b.header)
        ha.pop("seconds"), hb.pop("seconds")
        assert ha == hb, pa.name


def test_a_fully_cached_rerun_is_identical_and_another_seed_differs(random_models, first, tmp_path):
    root_a, mesh_a, doc_a = first
    import shutil

    wd = tmp_path / "w.rpg"
    shutil.copytree(root_a / "mesh.rpg", wd)
    mesh_c, doc_c = reconstruct(random_models, tmp_path / "c", wd=wd)
    assert mesh_c == mesh_a and doc_c["cache_hits"] == len(doc_c["stages"]) == 8
    mesh_d, doc_d = reconstruct(random_models, tmp_path / "d", seed=1, wd=wd)
    assert [s["stage"] for s in doc_d["stages"] if not s["cached"]] == ["modulate", "denoise", "extract"]
    assert mesh_d != mesh_a  # the seed reaches the output: the identity above is not vacuous


def test_invert_noise_file_is_byte_identical(random_models, tmp_path):
    shape, _ = random_models
    v = np.random.default_rng(0).normal(size=(800, 3))
    np.save(tmp_path / "c.npy", (0.6 * v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32))
    outs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.npz"
        res = runner.invoke(app, ["invert", str(tmp_path / "c.npy"), "-o", str(out), "--weights", str(shape),
                                  "--steps", "1", "--device", "cpu", "-q"])
        assert res.exit_code == 0, res.output
        outs.append(out.read_bytes())
    assert outs[0] == outs[1]
    with np.load(tmp_path / "a.npz") as z:
        assert np.isfinite(z["z_noise"]).all() and z["z_noise"].shape[0] == int(z["token_split"].sum())


def test_decoding_is_chunked_with_bounded_memory(tmp_path):
    """Hierarchical decoding at R = 256 in a fresh process: the SDF sees at most 8000 points per call,
    decodes a small fraction of the 257³ grid, and peak memory stays within a few copies of the grid
    (R = 384 with the VAE: `tools/fault_inject.py --memory`)."""
    probe = (
        "import resource, torch\n"
        "from rpg_cli.mesh.volume import DEFAULT_BATCH, decode_hierarchical\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "most = [0]\n"
        "def sdf(x):\n"
        "    most[0] = max(most[0], x.shape[0])\n"
        "    return 0.5 - x.norm(dim=-1)\n"
        "vol = decode_hierarchical(sdf, 256, band=0.05)\n"
        "grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base\n"
        "print(most[0], DEFAULT_BATCH, vol.num_queries, vol.grid.shape[0], grown, float(vol.grid[128, 128, 128]))\n"
    )
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    most, batch, queries, side, grown_kib, centre = r.stdout.split()
    assert int(most) <= int(batch) == 8000
    assert int(side) == 257 and float(centre) == pytest.approx(0.5, abs=1e-3)
    assert int(queries) < 0.2 * 257**3
    grid_kib = 257**3 * 4 / 1024
    assert int(grown_kib) < 4 * grid_kib, f"peak grew {int(grown_kib) / 1024:.0f} MiB for a {grid_kib / 1024:.0f} MiB grid"


# -- the network guard ---------------------------------------------------------------------------------
def test_the_network_guard_blocks_connections():
    with pytest.raises(AssertionError, match="network"):
        socket.create_connection(("example.com", 80), timeout=1)
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        with pytest.raises(AssertionError, match="network connection"):
            s.connect(("93.184.216.34", 80))
    finally:
        s.close()
    s6 = socket.socket(socket.AF_INET6, socket.SOCK_STREAM)
    try:
        with pytest.raises(AssertionError, match="network connection"):
            s6.connect(("2606:2800:220:1:248:1893:25c8:1946", 80, 0, 0))
    finally:
        s6.close()


def test_the_package_has_no_network_client_code():
    """No module of the package imports a network client (weights come from local folders only)."""
    root = Path(__file__).resolve().parents[1] / "src" / "rpg_cli"
    banned = ("import requests", "import urllib.request", "from urllib.request", "import http.client",
              "huggingface_hub", "hf_hub_download", "torch.hub", "import socket", "urlopen(")
    hits = [f"{p.relative_to(root)}: {b}" for p in root.rglob("*.py") for b in banned if b in p.read_text()]
    assert not hits, hits
