"""ShapeDiT (HunYuanDiTPlain) against the upstream golden outputs (golden/README.md, `dit_tiny`)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from rpg_cli.errors import InputError
from rpg_cli.models.hunyuan.dit import ShapeDiT, timestep_features


def _shared() -> Path:
    p = Path(__file__).resolve().parents[2] / "shared"
    return p if p.is_dir() else Path("/work/shared")


GOLDEN = _shared() / "reference" / "golden"


@pytest.fixture(scope="module")
def golden():
    d = load_file(str(GOLDEN / "dit_tiny.safetensors"))
    model = ShapeDiT(**json.loads((GOLDEN / "dit_tiny.json").read_text())).eval()
    model.load_state_dict({k[len("weights."):]: v for k, v in d.items() if k.startswith("weights.")}, strict=True)
    return model, d


def _close(a: torch.Tensor, b: torch.Tensor) -> None:
    assert a.shape == b.shape
    err = (a - b).abs().max().item()
    assert err <= 1e-5 * b.abs().max().item(), err


def test_velocity_case1_and_debug(golden):
    model, d = golden
    moe_blocks = [b for b in model.blocks if b.use_moe]
    assert [i for i, b in enumerate(model.blocks) if b.use_moe] == [5, 6]
    assert [i for i, b in enumerate(model.blocks) if b.skip_linear is not None] == [4, 5, 6]
    for b in moe_blocks:
        b.moe.record_routing = True
    with torch.no_grad():
        v, hidden = model(d["inputs.x"], d["inputs.t"], {"main": d["inputs.context"]}, return_hidden=True)
        _close(model.t_embedder(d["inputs.t"]), d["debug.t_token"])
    for i, h in enumerate(hidden):
        _close(h, d[f"debug.block{i}_out"])
    _close(v, d["outputs.velocity"])
    for i in (5, 6):
        idx, w = model.blocks[i].moe.last_routing
        gi, gw = d[f"debug.block{i}_topk_idx"], d[f"debug.block{i}_topk_weight"]
        assert idx.shape == gi.shape
        assert all(set(a.tolist()) == set(b.tolist()) for a, b in zip(idx, gi))
        # weights compared per expert id (the order within a row carries no meaning)
        _close(w.gather(1, idx.argsort(-1)), gw.gather(1, gi.argsort(-1)))
        # no renormalisation: the two scores sum to < 1
        assert (w.sum(-1) < 1 - 1e-3).all()


def test_velocity_case2_other_sizes(golden):
    model, d = golden
    with torch.no_grad():
        v = model(d["inputs.x_b"], d["inputs.t_b"], d["inputs.context_b"])
    _close(v, d["outputs.velocity_b"])


def test_batch_elements_independent_and_scalar_t(golden):
    model, d = golden
    x, t, c = d["inputs.x"], d["inputs.t"], d["inputs.context"]
    with torch.no_grad():
        both = model(x, t, c)
        one = model(x[1:], float(t[1]), c[1:])
    _close(one, both[1:])


def test_timestep_is_raw_not_times_1000(golden):
    feats = timestep_features(torch.tensor([0.5]), 32)
    omega = torch.exp(-torch.log(torch.tensor(10000.0)) * torch.arange(16) / 16)
    torch.testing.assert_close(feats[0, :16], torch.sin(0.5 * omega))
    torch.testing.assert_close(feats[0, 16:], torch.cos(0.5 * omega))


def test_bad_shapes_raise(golden):
    model, d = golden
    with pytest.raises(InputError, match="x"):
        model(torch.zeros(1, 4, 15), torch.zeros(1), d["inputs.context"][:1])
    with pytest.raises(InputError, match="context"):
        model(d["inputs.x"], d["inputs.t"], torch.zeros(2, 5, 63))
