"""DINOv2 (HF Dinov2Model layout) against the golden outputs (golden/README.md, `dino_tiny`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from rpg_cli.models.hunyuan.dinov2 import Dinov2Model, canonical_dinov2_keys


def _shared() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


GOLDEN = _shared() / "reference" / "golden"
NEW_NAMES = {
    "attention.attention.query": "attention.q_proj",
    "attention.attention.key": "attention.k_proj",
    "attention.attention.value": "attention.v_proj",
    "attention.output.dense": "attention.o_proj",
}


@pytest.fixture(scope="module")
def golden():
    d = load_file(str(GOLDEN / "dino_tiny.safetensors"))
    cfg = json.loads((GOLDEN / "dino_tiny.json").read_text())
    sd = {k[len("weights."):]: v for k, v in d.items() if k.startswith("weights.")}
    return cfg, sd, d


def _close(a, b):
    assert a.shape == b.shape
    assert (a - b).abs().max().item() <= 1e-5 * b.abs().max().item()


def _model(cfg, sd):
    m = Dinov2Model(cfg).eval()
    m.load_state_dict(sd, strict=True)
    return m


def test_last_hidden_state_and_debug(golden):
    cfg, sd, d = golden
    m = _model(cfg, sd)
    with torch.no_grad():
        out, hidden = m(d["inputs.pixel_values"], return_hidden=True)
    _close(hidden[0], d["debug.embeddings"])
    _close(hidden[1], d["debug.layer0_out"])
    _close(hidden[2], d["debug.layer1_out"])
    _close(out, d["outputs.last_hidden_state"])


def test_transformers5_names_load_strictly(golden):
    cfg, sd, d = golden
    new = {}
    for k, v in sd.items():
        for old, nw in NEW_NAMES.items():
            k = k.replace(old, nw)
        new[k] = v
    assert any("q_proj" in k for k in new)
    m = _model(cfg, new)  # module pre-hook renames
    with torch.no_grad():
        _close(m(d["inputs.pixel_values"]), d["outputs.last_hidden_state"])
    assert canonical_dinov2_keys(new).keys() == sd.keys()


def test_position_embedding_interpolation(golden):
    cfg, sd, d = golden
    m = _model(cfg, sd)
    x = torch.randn(1, 3, 84, 42)
    with torch.no_grad():
        out = m(x)
    assert out.shape == (1, 1 + 6 * 3, 64)
    pos = m.embeddings.interpolate_pos_encoding(18, 84, 42)
    grid = sd["embeddings.position_embeddings"][:, 1:].reshape(1, 4, 4, 64).permute(0, 3, 1, 2)
    want = F.interpolate(grid, size=(6, 3), mode="bicubic", align_corners=False).permute(0, 2, 3, 1).reshape(1, 18, 64)
    torch.testing.assert_close(pos[:, 1:], want)
    torch.testing.assert_close(pos[:, :1], sd["embeddings.position_embeddings"][:, :1])
