"""tools/train_common.py: the step schedule, the data cursor, shard loading and resumable checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import load_tool

T = load_tool("train_common")


def test_schedule_warms_up_then_decays_to_the_floor():
    lr = [T.lr_at_step(s, 1000, 1.0, warmup=100) for s in range(1001)]
    assert lr[0] == pytest.approx(0.01) and lr[99] == pytest.approx(1.0)
    assert all(a <= b + 1e-12 for a, b in zip(lr[:100], lr[1:100]))  # rising during warm-up
    assert all(a >= b - 1e-12 for a, b in zip(lr[100:], lr[101:]))  # then never rising
    assert lr[1000] == pytest.approx(0.05) and lr[550] == pytest.approx(0.525)



def test_a_resumed_run_keeps_its_own_learning_rate_unless_one_is_given():
    new = T.RunState(args={"lr": None})
    assert T.sitting_lr(None, new) == (T.DEFAULT_LR, None) and new.args["lr"] == T.DEFAULT_LR  # a new run: default
    run = T.RunState(args={"lr": 1e-4})
    assert T.sitting_lr(None, run) == (1e-4, None) and run.args["lr"] == 1e-4  # resumed without --lr: its own
    lr, note = T.sitting_lr(3e-5, run)
    assert lr == 3e-5 and run.args["lr"] == 3e-5 and "0.0001 -> 3e-05" in note  # given: it wins and is recorded
    assert T.sitting_lr(None, run) == (3e-5, None)  # so the next sitting keeps it
    assert T.sitting_lr(None, T.RunState()) == (T.DEFAULT_LR, None)  # a run from before the option recorded none


def test_a_tail_anneals_from_the_current_rate_to_the_floor_without_a_jump():
    st = T.RunState(step=300, total=1000)
    before = T.scheduled_lr(st, 1.0, warmup=100)
    assert before == pytest.approx(T.lr_at_step(300, 1000, 1.0, warmup=100))  # no tail: the plain schedule
    line = T.start_tail(st, 200, 1.0, warmup=100)
    assert st.total == 500 and st.tail == {"start": 300, "lr": before} and "step 500" in line
    lr = []
    for s in range(300, 501):
        st.step = s
        lr.append(T.scheduled_lr(st, 1.0, warmup=100))
    assert lr[0] == pytest.approx(before) and lr[-1] == pytest.approx(0.05)  # continuous, then at the floor
    assert lr[100] == pytest.approx(0.05 + (before - 0.05) / 2)  # cosine: halfway in rate at halfway in steps
    assert all(a >= b - 1e-12 for a, b in zip(lr, lr[1:]))
    st.step = 700
    assert T.scheduled_lr(st, 1.0, warmup=100) == pytest.approx(0.05)  # past the end: stays at the floor
    with pytest.raises(ValueError):
        T.start_tail(st, 0, 1.0)

def test_cursor_walks_a_permutation_per_epoch_and_resumes_exactly():
    c = T.Cursor(n=7, seed=3)
    first = np.concatenate([c.take(3) for _ in range(3)])[:7]
    assert sorted(first.tolist()) == list(range(7))
    a = T.Cursor(n=7, seed=3)
    a.take(5)
    b = T.Cursor(**a.state())
    assert a.take(11).tolist() == b.take(11).tolist()
    assert T.Cursor(n=7, seed=4).take(7).tolist() != T.Cursor(n=7, seed=3).take(7).tolist()


def test_shards_load_in_plan_order_once_and_skip_unreadable(tmp_path):
    d = tmp_path / "train"
    d.mkdir()
    np.savez(d / "geo_0000004.npz", item=np.arange(4, 8), x=np.arange(4, 8) * 10)
    np.savez(d / "geo_0000000.npz", item=np.arange(0, 5), x=np.arange(0, 5) * 10)  # overlaps item 4
    (d / "geo_0000008.npz").write_bytes(b"partial")  # a shard being written
    s = T.ShardSet(tmp_path, "train")
    assert s.cat["item"].tolist() == list(range(8)) and s.cat["x"].tolist() == [10 * i for i in range(8)]
    np.savez(d / "geo_0000008.npz", item=np.arange(8, 10), x=np.arange(8, 10) * 10)
    assert s.refresh() == 10 and s.cat["item"][-1] == 9
    assert T.ShardSet(tmp_path, "train", limit=4).cat["item"].tolist() == list(range(5))


def test_checkpoint_round_trip_keeps_the_run_and_halves_the_moments(tmp_path):
    torch.manual_seed(0)
    model = torch.nn.Linear(64, 64)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(4, 64)).square().mean().backward()
    opt.step()
    rng = np.random.default_rng(5)
    st = T.RunState(step=12, total=100, cursor={"n": 3, "seed": 0, "epoch": 1, "pos": 2},
                    history=[{"step": 10, "train": 0.5, "val": 0.4}, {"step": 12, "train": 0.3, "val": 0.35}])
    T.save_run(tmp_path / "run", model, opt, st, rng, "test")
    ck = torch.load(tmp_path / "run" / "optim.pt", weights_only=False)
    assert ck["opt"]["state"][0]["exp_avg"].dtype == torch.bfloat16 and ck["step"] == 12
    assert (tmp_path / "run" / "curve.png").stat().st_size > 1000
    model2 = torch.nn.Linear(64, 64)
    opt2 = torch.optim.AdamW(model2.parameters(), lr=1e-3)
    rng2 = np.random.default_rng(0)
    got = T.load_checkpoint(tmp_path / "run" / "ckpt.pt", model2, opt2, rng2)
    assert got.step == 12 and got.cursor == st.cursor and got.history == st.history
    assert torch.equal(model2.weight, model.weight) and rng2.integers(1 << 30) == rng.integers(1 << 30)
    m1, m2 = opt.state_dict()["state"][0]["exp_avg"], opt2.state_dict()["state"][0]["exp_avg"]
    assert m2.dtype == torch.float32 and torch.allclose(m1, m2, rtol=1e-2, atol=1e-8)


def test_runs_compare_at_equal_wall_time():
    cr = load_tool("compare_runs")
    fast = [{"step": 100, "wall_s": 100.0, "val": 0.5}, {"step": 200, "wall_s": 200.0, "val": 0.3},
            {"step": 300, "wall_s": 300.0, "val": 0.35}, {"step": 400, "wall_s": 400.0, "val": 0.1}]
    slow = [{"step": 50, "wall_s": 150.0, "val": 0.4}, {"step": 100, "wall_s": 310.0, "val": 0.25}]
    res = cr.compare({"fast": fast, "slow": slow})
    assert res["at_wall_s"] == 310.0  # the longest time both reached: fast's 400 s evaluation is not counted
    assert res["runs"]["fast"]["val"] == 0.3 and res["runs"]["fast"]["best_step"] == 200
    assert res["winner"] == "slow" and res["runs"]["slow"]["s_per_step"] == pytest.approx(3.1)
    assert cr.compare({"fast": fast, "slow": slow}, at=120.0)["winner"] == "fast"
    assert cr.compare({"fast": fast, "slow": slow}, at=50.0)["winner"] is None


def test_a_stale_optimiser_file_resets_the_moments_not_the_weights(tmp_path, capsys):
    model = torch.nn.Linear(4, 4)
    opt = torch.optim.AdamW(model.parameters())
    model(torch.randn(2, 4)).sum().backward()
    opt.step()
    rng = np.random.default_rng(0)
    T.save_run(tmp_path, model, opt, T.RunState(step=5, total=10), rng, "t")
    T.save_checkpoint(tmp_path / "other.pt", model, opt, T.RunState(step=6, total=10), rng)  # optim.pt: step 6
    m2 = torch.nn.Linear(4, 4)
    o2 = torch.optim.AdamW(m2.parameters())
    st = T.load_checkpoint(tmp_path / "ckpt.pt", m2, o2, np.random.default_rng(1))
    assert st.step == 5 and torch.equal(m2.weight, model.weight) and not o2.state_dict()["state"]
    assert "moments reset" in capsys.readouterr().err


def test_bf16_autocast_only_where_the_cpu_has_native_bf16(monkeypatch, tmp_path, capsys):
    log = tmp_path / "train.log"
    monkeypatch.setenv("RPG_CPU_FLAGS", "avx2 fma")  # an AVX2-only CPU: torch would emulate bf16
    assert T.use_bf16_autocast(False, log) is False
    assert "no native bf16" in capsys.readouterr().err and "training in fp32" in log.read_text()
    monkeypatch.setenv("RPG_CPU_FLAGS", "avx2 amx_bf16")
    assert T.use_bf16_autocast(False, log) is True
    assert T.use_bf16_autocast(True, log) is False  # --fp32 wins


def test_weight_ema_warms_up_averages_and_resumes_only_at_its_step(tmp_path):
    m = torch.nn.Linear(2, 1)
    m.register_buffer("count", torch.tensor(3))  # an integer buffer is carried, not averaged
    with torch.no_grad():
        m.weight.fill_(0.0)
    e = T.WeightEMA(m, decay=0.9)
    with torch.no_grad():
        m.weight.fill_(1.0)
    e.update(m)  # first update: decay min(0.9, 1/10) = 0.1, so 90 % of the way to the new weights
    assert torch.allclose(e.shadow["weight"], torch.full((1, 2), 0.9))
    for _ in range(200):
        e.update(m)
    assert torch.allclose(e.shadow["weight"], torch.ones(1, 2), atol=1e-6) and "count" not in e.shadow
    with torch.no_grad():
        m.weight.fill_(5.0)
    e.update(m)  # warmed up: the full decay
    assert torch.allclose(e.shadow["weight"], torch.full((1, 2), 1.4))
    sd = e.state_dict_for(m)
    assert torch.allclose(sd["weight"], torch.full((1, 2), 1.4)) and sd["count"].item() == 3
    assert torch.equal(sd["bias"], e.shadow["bias"])
    e.save(tmp_path / "ema.pt", step=7)
    fresh = T.WeightEMA(m, decay=0.9)
    assert not fresh.load(tmp_path / "ema.pt", step=8)  # an average of another step is not taken
    assert torch.equal(fresh.shadow["weight"], m.weight) and fresh.updates == 0
    assert fresh.load(tmp_path / "ema.pt", step=7)
    assert fresh.updates == e.updates and torch.equal(fresh.shadow["weight"], e.shadow["weight"])
    assert not T.WeightEMA(m, 0.9).load(tmp_path / "missing.pt", step=7)


def test_family_repeats_list_the_chosen_families_k_times():
    plan = ["chair", "box", "fish"]  # item i is plan[i % 3]
    items = np.asarray([0, 1, 2, 3, 4, 5, 7])  # chair, box, fish, chair, box, fish, box
    rows = np.arange(len(items))
    out = T.repeated_rows(rows, items, plan, {"legacy": 3, "box": 2})
    counts = np.bincount(out, minlength=len(rows))
    assert counts.tolist() == [3, 2, 1, 3, 2, 1, 2]  # chairs (legacy) 3x, boxes 2x, fish once
    assert out[: len(rows)].tolist() == rows.tolist()  # the rows first, in order: the cursor permutes
    assert T.repeated_rows(rows, items, plan, {}) is rows
    # a family named itself wins over its group
    assert np.bincount(T.repeated_rows(rows, items, plan, {"legacy": 3, "chair": 1})).tolist() == [1] * 7


def test_family_repeat_specs_are_checked(capsys):
    assert T.parse_family_repeats(["legacy=3", "box=2"]) == {"legacy": 3, "box": 2}
    for bad in ("legacy", "nope=2", "box=0", "box=x"):
        with pytest.raises(SystemExit) as e:
            T.parse_family_repeats([bad])
        assert e.value.code == 2
        assert "--family-repeat" in capsys.readouterr().err
