"""Resumable training for the rpg-tiny v2 trainers (tools/, not part of the installed CLI).

A run lives in one folder (`checkpoints/<model>/` in the repository, outside the package):
    ckpt.pt       model (fp32 master weights), step, the schedule's total, the data cursor (epoch,
                  position), the numpy and torch RNG states, the run's arguments and its loss history;
    optim.pt      the optimiser with its moments in bfloat16, tagged with its step (two files, so each
                  stays < 50 MB for the v2 sizes). Both written atomically (temp + rename).
    curve.json    the loss history (train EMA and validation per evaluation), and
    curve.png     the same drawn, so a person can judge the run at a glance.
The best weights by validation loss are exported separately by each trainer (`best.pt` under runs/, and
shipped from there), so a run that gets worse never replaces better weights.

Schedule: linear warm-up then cosine decay over `total` steps, by step (not by wall time), so a run
stopped and resumed in another session follows the same curve. The data cursor walks a seeded
permutation of the training items, epoch by epoch.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINTS = ROOT / "checkpoints"
OPTIM_FILE = "optim.pt"


def lr_at_step(step: int, total: int, base: float, warmup: int = 500, floor: float = 0.05) -> float:
    """Linear warm-up over `warmup` steps, then cosine from `base` to `floor * base` at `total`."""
    if step < warmup:
        return base * max(step + 1, 1) / warmup
    p = min((step - warmup) / max(total - warmup, 1), 1.0)
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * p)))


def scheduled_lr(state: "RunState", base: float, warmup: int = 500, floor: float = 0.05) -> float:
    """The learning rate of `state`'s step: `lr_at_step` over its schedule, or, once a tail is set
    (`start_tail`), a cosine from the rate the tail started at down to `floor * base` at `state.total`."""
    if not state.tail:
        return lr_at_step(state.step, state.total, base, warmup, floor)
    start, lr0 = int(state.tail["start"]), float(state.tail["lr"])
    p = min(max(state.step - start, 0) / max(state.total - start, 1), 1.0)
    end = floor * base
    return end + (lr0 - end) * 0.5 * (1 + math.cos(math.pi * p))


DEFAULT_LR = 4e-4


def sitting_lr(given: float | None, state: "RunState", default: float = DEFAULT_LR) -> tuple[float, str | None]:
    """The base learning rate of this sitting and, when it changes the run's, the line to log. A rate given on
    the command line wins and is recorded in the run's arguments, so the next sitting keeps it; without one a
    resumed run keeps its own (the last sitting's), and a run that recorded none gets `default`. (A trainer's
    `--lr` default used to be 4e-4 whatever the run had: a run started at 1e-4 and resumed without `--lr`
    jumped to 4e-4.)"""
    own = state.args.get("lr")
    lr = float(given if given is not None else own if own is not None else default)
    state.args["lr"] = lr
    if own is not None and float(own) != lr:
        return lr, f"base lr {float(own):.3g} -> {lr:.3g} (--lr)"
    return lr, None


def start_tail(state: "RunState", steps: int, base: float, warmup: int = 500, floor: float = 0.05) -> str:
    """Shorten a resumed run's schedule: from the current step, anneal for `steps` more steps, continuously
    from the rate it has now (no jump), to the floor. Returns the line to log."""
    if steps < 1:
        raise ValueError(f"a tail needs at least one step, not {steps}")
    lr0 = scheduled_lr(state, base, warmup, floor)
    old = state.total
    state.tail = {"start": state.step, "lr": lr0}
    state.total = state.step + steps
    return (f"cosine tail: from step {state.step} (lr {lr0:.3g}) to the floor {floor * base:.3g} at step "
            f"{state.total} (the schedule ran to {old})")


@dataclass
class Cursor:
    """Position in a seeded per-epoch permutation of `n` items."""

    n: int
    seed: int
    epoch: int = 0
    pos: int = 0

    def _perm(self) -> np.ndarray:
        return np.random.default_rng([self.seed, self.epoch]).permutation(self.n)

    def take(self, k: int) -> np.ndarray:
        out = []
        perm = self._perm()
        while len(out) < k:
            if self.pos >= self.n:
                self.epoch, self.pos = self.epoch + 1, 0
                perm = self._perm()
            out.append(int(perm[self.pos]))
            self.pos += 1
        return np.asarray(out)

    def state(self) -> dict[str, int]:
        return {"n": self.n, "seed": self.seed, "epoch": self.epoch, "pos": self.pos}


def _half_moments(opt_state: dict) -> dict:
    """AdamW state with its moment tensors in bfloat16 (the step counters stay as they are)."""
    out = {"param_groups": opt_state["param_groups"], "state": {}}
    for k, st in opt_state["state"].items():
        out["state"][k] = {n: (v.to(torch.bfloat16) if torch.is_tensor(v) and v.dim() > 0 else v)
                           for n, v in st.items()}
    return out


def _full_moments(opt_state: dict) -> dict:
    out = {"param_groups": opt_state["param_groups"], "state": {}}
    for k, st in opt_state["state"].items():
        out["state"][k] = {n: (v.float() if torch.is_tensor(v) and v.dim() > 0 else v) for n, v in st.items()}
    return out


def atomic_save(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


@dataclass
class RunState:
    """What a checkpoint holds besides the model and optimiser."""

    step: int = 0
    total: int = 0
    elapsed: float = 0.0
    cursor: dict = field(default_factory=dict)
    history: list = field(default_factory=list)  # {"step", "wall_s", "train", "val"?, ...}
    best_val: float = float("inf")
    best_step: int = -1
    args: dict = field(default_factory=dict)
    tail: dict = field(default_factory=dict)  # {"start", "lr"} once `start_tail` shortened the schedule


def save_checkpoint(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, state: RunState,
                    np_rng: np.random.Generator) -> None:
    """`path` (weights, run state, RNGs) and `optim.pt` beside it (the moments in bf16, tagged with the step):
    two files, so that each stays under 50 MB for models up to ~12 M parameters. optim.pt is written first;
    a sitting killed between the two leaves a pair whose steps differ, which `load_checkpoint` detects."""
    atomic_save({"opt": _half_moments(opt.state_dict()), "step": state.step}, path.with_name(OPTIM_FILE))
    atomic_save({"model": model.state_dict(), "run": state.__dict__, "optim_file": OPTIM_FILE,
                 "np_rng": np_rng.bit_generator.state, "torch_rng": torch.get_rng_state()}, path)


def save_run(run: Path, model: torch.nn.Module, opt: torch.optim.Optimizer, state: RunState,
             np_rng: np.random.Generator, title: str, keys: tuple[str, ...] = ("train", "val")) -> None:
    """The run folder's three files: ckpt.pt, curve.json and curve.png (the history's `keys` drawn)."""
    save_checkpoint(run / "ckpt.pt", model, opt, state, np_rng)
    write_json(run / "curve.json", state.history)
    draw_curve(state.history, run / "curve.png", title, keys=keys)


ENCODER_PARTS = ("encoder.", "pre_kl.")
"""A ShapeVAE's encoder side: the latent space a DiT is trained in (`train_vae_v2.py --freeze-encoder` keeps it)."""


def moved_encoder_keys(old: dict, new: dict) -> list[str]:
    """The encoder-side keys (`ENCODER_PARTS`) of VAE state dict `old` that `new` lacks or holds different values
    for: empty when both VAEs put every cloud at the same latent (a DiT of one serves the other)."""
    return [k for k in old if k.startswith(ENCODER_PARTS)
            and (k not in new or old[k].shape != new[k].shape or not torch.equal(old[k].float(), new[k].float()))]


def run_args(path: Path) -> dict:
    """The arguments a run's checkpoint recorded ({} when there is no checkpoint yet): what a trainer must know
    (its architecture) before it builds the model the checkpoint is loaded into."""
    if not path.exists():
        return {}
    return dict(torch.load(path, weights_only=False, map_location="cpu")["run"].get("args") or {})


def load_checkpoint(path: Path, model: torch.nn.Module, opt: torch.optim.Optimizer,
                    np_rng: np.random.Generator) -> RunState:
    ck = torch.load(path, weights_only=False, map_location="cpu")
    model.load_state_dict(ck["model"])
    if "opt" in ck:  # one-file checkpoints (before optim.pt)
        opt.load_state_dict(_full_moments(ck["opt"]))
    else:
        op = path.with_name(ck.get("optim_file", OPTIM_FILE))
        o = torch.load(op, weights_only=False, map_location="cpu") if op.exists() else None
        if o is not None and o["step"] == ck["run"]["step"]:
            opt.load_state_dict(_full_moments(o["opt"]))
        else:  # the weights are kept; AdamW starts from zero moments (its own bias correction warms it up)
            print(f"{op}: {'missing' if o is None else 'from step %d' % o['step']}, not step "
                  f"{ck['run']['step']}: optimiser moments reset", file=sys.stderr)
    np_rng.bit_generator.state = ck["np_rng"]
    torch.set_rng_state(ck["torch_rng"])
    return RunState(**ck["run"])


class WeightEMA:
    """An exponential moving average of a model's floating-point weights (fp32), for sampling: a diffusion
    model's averaged weights sample better than its last ones while the learning rate is high. The decay
    warms up as min(decay, (1 + n) / (10 + n)) over the n updates since the average began, so an average
    started mid-run (a resumed checkpoint without one) is not anchored to the weights it started from."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay, self.updates = decay, 0
        self.shadow = {k: v.detach().float().clone() for k, v in model.state_dict().items()
                       if v.dtype.is_floating_point}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for k, v in model.state_dict().items():
            if k in self.shadow:
                self.shadow[k].lerp_(v.detach().float(), 1.0 - d)
        self.updates += 1

    def state_dict_for(self, model: torch.nn.Module) -> dict[str, torch.Tensor]:
        """`model`'s state dict with the averaged weights in place of the floating-point ones."""
        return {k: self.shadow[k].to(v.dtype) if k in self.shadow else v for k, v in model.state_dict().items()}

    def save(self, path: Path, step: int) -> None:
        atomic_save({"shadow": self.shadow, "updates": self.updates, "decay": self.decay, "step": step}, path)

    def load(self, path: Path, step: int) -> bool:
        """Take the average saved at `path` if it belongs to checkpoint step `step`; False (and keep the fresh
        one) otherwise."""
        if not path.exists():
            return False
        e = torch.load(path, weights_only=False, map_location="cpu")
        if e.get("step") != step or set(e["shadow"]) != set(self.shadow):
            return False
        self.shadow, self.updates = e["shadow"], int(e["updates"])
        return True


def use_bf16_autocast(fp32_flag: bool, log: Path | None = None) -> bool:
    """Whether a trainer runs bf16 autocast: not when `--fp32` is given, nor on a CPU without native bf16
    arithmetic (AVX512-BF16 / AMX; `rpg_cli.models.precision.cpu_native`), where torch emulates bf16 and a
    step is ~10x slower than in fp32 (measured: DiT v2-s, batch 16, 2 threads on an AVX2-only EPYC:
    71 s/step bf16, 6.7 s/step fp32)."""
    from rpg_cli.models.precision import cpu_native

    if fp32_flag:
        return False
    if not cpu_native("bf16"):
        msg = "this CPU has no native bf16 arithmetic (AVX512-BF16 / AMX): training in fp32"
        print(msg, file=sys.stderr, flush=True)
        if log is not None:
            with open(log, "a") as fh:
                fh.write(time.strftime("%H:%M:%S ") + msg + "\n")
        return False
    return True


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, params, max_norm: float = 1.0) -> None:
    """One update: gradients of `loss`, clipped to `max_norm` (global L2), then the optimiser's step."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, max_norm)
    opt.step()


class StopFlag:
    """Set by SIGTERM/SIGINT so the loop saves a checkpoint and exits cleanly."""

    def __init__(self) -> None:
        self.stop = False
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._set)

    def _set(self, *_: Any) -> None:
        self.stop = True


def draw_curve(history: list[dict], path: Path, title: str, keys: tuple[str, ...] = ("train", "val"),
               size: tuple[int, int] = (720, 400)) -> None:
    """A log-scale loss curve (loss against step) with PIL: one polyline per key present in `history`."""
    from PIL import Image, ImageDraw

    W, H = size
    L, R, T, B = 70, 20, 30, 45
    img = Image.new("RGB", size, "white")
    d = ImageDraw.Draw(img)
    series = {k: [(h["step"], h[k]) for h in history if h.get(k) is not None and h[k] > 0] for k in keys}
    pts = [p for s in series.values() for p in s]
    d.text((L, 8), title, fill="black")
    if len(pts) < 2:
        img.save(path)
        return
    x0, x1 = min(p[0] for p in pts), max(p[0] for p in pts)
    y0, y1 = math.log10(min(p[1] for p in pts)), math.log10(max(p[1] for p in pts))
    if y1 - y0 < 1e-6:
        y0, y1 = y0 - 0.5, y1 + 0.5
    x1 = max(x1, x0 + 1)

    def xy(step: float, v: float) -> tuple[float, float]:
        return (L + (step - x0) / (x1 - x0) * (W - L - R), T + (y1 - math.log10(v)) / (y1 - y0) * (H - T - B))

    d.rectangle([L, T, W - R, H - B], outline="black")
    for k in range(5):
        yv = y0 + (y1 - y0) * k / 4
        _, py = xy(x0, 10 ** yv)
        d.line([L - 4, py, L, py], fill="black")
        d.text((4, py - 6), f"{10 ** yv:.3g}", fill="black")
        sx = x0 + (x1 - x0) * k / 4
        px, _ = xy(sx, 10 ** y0)
        d.line([px, H - B, px, H - B + 4], fill="black")
        d.text((px - 15, H - B + 8), f"{int(sx)}", fill="black")
    d.text(((W - L) // 2 + L - 10, H - 18), "step", fill="black")
    colours = {"train": (40, 90, 200), "val": (220, 80, 30)}
    for i, (k, s) in enumerate(series.items()):
        if len(s) >= 2:
            d.line([xy(*p) for p in s], fill=colours.get(k, (60, 160, 60)), width=2)
        d.text((W - R - 120, T + 8 + 14 * i), f"-- {k}", fill=colours.get(k, (60, 160, 60)))
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)


class ShardSet:
    """The `<kind>_*.npz` shards of one split (tools/make_world_data.py) in memory, in plan-item order.

    `cat[key]` holds every loaded item stacked on axis 0, once (no per-shard copies are kept; `limit`: only the
    shards that start below that plan item); `refresh()` picks up shards written since
    (a shard still being written is skipped until it is complete). Subclasses say which arrays to keep
    and how (`arrays(npz) -> dict`); every dict must include `item`.
    """

    kind = "geo"

    def __init__(self, root: Path, split: str, limit: int | None = None) -> None:
        self.dir = Path(root) / split
        self.limit = limit  # only shards whose first plan item is below this
        self.files: list[Path] = []
        self.cat: dict[str, np.ndarray] = {}
        self.refresh()

    def arrays(self, npz) -> dict[str, np.ndarray]:
        return {k: npz[k] for k in npz.files}

    def refresh(self) -> int:
        new = sorted(p for p in self.dir.glob(f"{self.kind}_*.npz") if p not in self.files and (
            self.limit is None or int(p.stem.split("_")[-1]) < self.limit))
        parts: dict[str, list[np.ndarray]] = {k: [v] for k, v in self.cat.items()}  # what is loaded comes first
        for p in new:
            try:
                with np.load(p) as d:
                    arrays = self.arrays(d)
            except Exception:  # a shard being written
                continue
            self.files.append(p)
            for k, v in arrays.items():
                parts.setdefault(k, []).append(v)
        if len(parts.get("item", [])) > (1 if self.cat else 0):  # plan order; an item in two shards kept once
            _, order = np.unique(np.concatenate(parts["item"]), return_index=True)
            self.cat = {}  # one copy in memory: the old arrays go as the new ones are built
            for k in list(parts):
                self.cat[k] = np.concatenate(parts.pop(k))[order]
        return len(self)

    def __len__(self) -> int:
        return int(self.cat["item"].shape[0]) if self.cat else 0


def require_item_cameras(npz) -> None:
    """SystemExit (not swallowed by `ShardSet.refresh`) for a views shard written before every item had its
    own cameras: those shards reuse one camera rig for all the families of a seed (tools/make_world_data.py
    `camera_seed`), a rig set too small to learn cameras from."""
    if "camera_seed" not in npz.files:
        name = getattr(getattr(npz, "fid", None), "name", "a views shard")
        raise SystemExit(f"{name}: written without per-item cameras (no 'camera_seed'); regenerate the views "
                         "with tools/make_world_data.py into a new --out")


def parse_family_repeats(specs: list[str]) -> dict[str, int]:
    """`NAME=K` strings (a family of the corpus, or a family group such as `legacy`) -> {NAME: K}, K ≥ 1;
    a malformed one is a one-line SystemExit (exit 2 by argparse's convention)."""
    from rpg_cli.corpus import CATEGORIES, FAMILY_GROUP

    out: dict[str, int] = {}
    names = set(CATEGORIES) | set(FAMILY_GROUP.values())
    for spec in specs:
        name, sep, k = spec.partition("=")
        if not sep or name not in names or not k.isdigit() or int(k) < 1:
            print(f"error: --family-repeat {spec!r}: need NAME=K with NAME a family or one of the groups "
                  f"{sorted(set(FAMILY_GROUP.values()))} and K an integer >= 1", file=sys.stderr)
            raise SystemExit(2)
        out[name] = int(k)
    return out


def repeated_rows(rows: np.ndarray, items: np.ndarray, plan_families: list[str], repeats: dict[str, int]
                  ) -> np.ndarray:
    """Training rows with those of chosen families listed K times, so that one epoch of the data cursor draws
    them K times as often: `rows` index `items` (plan items; item i is family `plan_families[i % F]`,
    tools/make_world_data.py's rule), `repeats` maps a family or a family group to K (a family named itself
    wins over its group). Order kept (rows first, then each extra copy), so the cursor's permutation is the
    only randomness."""
    from rpg_cli.corpus import FAMILY_GROUP

    if not repeats:
        return rows
    F = len(plan_families)
    fam = [plan_families[int(items[r]) % F] for r in rows]
    k = np.asarray([repeats.get(f, repeats.get(FAMILY_GROUP.get(f, ""), 1)) for f in fam], np.int64)
    extra = [rows[k > c] for c in range(1, int(k.max()))]
    return np.concatenate([rows, *extra]) if extra else rows


def stopped_line(state: RunState, stop: "StopFlag", timer: "Timer") -> str:
    """The last log line of a sitting: where it stopped, why (signal, time budget, end of schedule), best val."""
    why = "signal" if stop.stop else "time" if timer.over() else "done"
    return f"stopped at step {state.step} ({why}), best val {state.best_val:.4f} at step {state.best_step}"


def running_mean(previous: float | None, value: float, keep: float = 0.98) -> float:
    """The smoothed training loss the trainers log and record as `train`."""
    return value if previous is None else keep * previous + (1.0 - keep) * value


class Timer:
    def __init__(self, budget_s: float, already: float = 0.0) -> None:
        self.t0 = time.time() - already
        self.budget = budget_s
        self.session_start = time.time()

    def elapsed(self) -> float:
        return time.time() - self.t0

    def session(self) -> float:
        return time.time() - self.session_start

    def over(self) -> bool:
        return self.session() >= self.budget
