"""Shared fixtures: paths to ../shared, small random-weight model folders in the official layouts, and
a guard that no test opens a network connection."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

# One intra-op thread: on a loaded 2-core machine two OpenMP threads spin against each other and
# small ops get ~100× slower; results are only compared within one thread count anyway.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# `--dtype auto` resolves to fp32 in tests on every CPU (no native-bf16 flags); tests of the bf16/fp16
# paths set RPG_CPU_FLAGS themselves
os.environ.setdefault("RPG_CPU_FLAGS", "")
try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

HERE = Path(__file__).resolve().parent


def _shared() -> Path:
    for cand in (HERE.parents[1] / "shared", Path("/work/shared")):
        if cand.is_dir():
            return cand
    return HERE.parents[1] / "shared"


SHARED = _shared()
TOOLS = Path(__file__).resolve().parents[1] / "tools"


def load_tool(name: str):
    """A script of tools/ (not a package) imported as a module, for testing its functions."""
    import importlib.util
    import sys

    if str(TOOLS) not in sys.path:  # tools import their siblings (tiny_common, train_common)
        sys.path.insert(0, str(TOOLS))
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    if name in sys.modules and getattr(sys.modules[name], "__file__", None) == str(TOOLS / f"{name}.py"):
        return sys.modules[name]  # already imported (a tool imports its siblings by name)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod
REAL = SHARED / "data" / "real"
GOLDEN = SHARED / "reference" / "golden"


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    """Any attempt to open an internet socket fails the test (models never touch the network)."""

    real_connect = socket.socket.connect

    def guarded(self, address):
        if self.family in (socket.AF_INET, socket.AF_INET6):
            host = address[0] if isinstance(address, tuple) else address
            if host not in ("127.0.0.1", "localhost", "::1"):
                raise AssertionError(f"a test tried to open a network connection to {address!r}")
        return real_connect(self, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)
    monkeypatch.setattr(socket, "create_connection", lambda *a, **k: (_ for _ in ()).throw(AssertionError("network")))


def asymmetric_mesh():
    """A box with a tower and a ball on one side: no rotational symmetry about any axis (alignment tests)."""
    import numpy as np
    import trimesh

    a = trimesh.creation.box((1.0, 0.6, 0.4))
    b = trimesh.creation.box((0.3, 0.8, 0.3))
    b.apply_translation((0.35, 0.5, 0.0))
    c = trimesh.creation.icosphere(2, 0.25)
    c.apply_translation((-0.4, 0.1, 0.35))
    m = trimesh.util.concatenate([a, b, c])
    return np.asarray(m.vertices), np.asarray(m.faces)


def build_random_models(root: Path, multiview: bool = True, seed: int = 0) -> tuple[Path, Path]:
    """Small random-weight models in the official layouts: `<root>/shape/hunyuan3d-dit-v2-1/` and
    `<root>/recon/` (config.json + model.safetensors). Same classes and loaders as the real ones."""
    import torch

    from rpg_cli.models.hunyuan.loader import build_modules, make_config, save_pretrained
    from rpg_cli.models.vggt.vggt import VGGT, save_pretrained as save_vggt

    torch.manual_seed(seed)
    vae = json.loads((GOLDEN / "vae_tiny.json").read_text())
    vae.update(num_latents=32, pc_size=512)
    dit = json.loads((GOLDEN / "dit_tiny.json").read_text())
    dino = json.loads((GOLDEN / "dino_tiny.json").read_text())
    cfg = make_config(dit, vae, dino, rpg={"max_views": 4, "multiview": multiview, "image_size": 56}, image_size=56)
    d, c, v = build_modules(cfg, multiview=multiview)
    shape = root / "shape"
    save_pretrained({"model": d, "vae": v, "conditioner": c}, shape, config=cfg)
    vcfg = json.loads((GOLDEN / "vggt_tiny.json").read_text())
    model = VGGT.from_config({**vcfg, "rpg": {"kind": "ca-vggt", "max_views": 8, "image_size": 56}})
    recon = root / "recon"
    save_vggt(model, recon)
    cj = json.loads((recon / "config.json").read_text())
    cj["rpg"] = {**cj.get("rpg", {}), "kind": "ca-vggt", "max_views": 8, "image_size": 56}
    (recon / "config.json").write_text(json.dumps(cj))
    return shape, recon


@pytest.fixture(scope="session")
def random_models(tmp_path_factory) -> tuple[Path, Path]:
    return build_random_models(tmp_path_factory.mktemp("models"))
