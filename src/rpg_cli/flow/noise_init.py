"""Initial noise of the DiT sampler: Noise-Pad, confidence interpolation and the four ablation inits.

method.md §3 table, with ONE seeded draw R [T, C] per run (`draw_noise`), shared by every init:

| init     | tokens inverted | Z_noise                                          |
|----------|-----------------|--------------------------------------------------|
| `random` | 0               | R                                                |
| `inv`    | T               | Z_inv                                            |
| `pad`    | Q (T/2)         | [Z_inv, R[Q:]]                                   |
| `interp` | Q (T/2)         | [√α·Z_inv + √(1−α)·R[:Q], R[Q:]]                 |

Rows are tokens; the inverted tokens come first, the random padding after.
"""

from __future__ import annotations

import torch

from rpg_cli.checks import check_shape
from rpg_cli.errors import InputError

INITS = ("random", "inv", "pad", "interp")


def draw_noise(num_tokens: int, channels: int, seed: int) -> torch.Tensor:
    """-> R [T, C] float32 standard normal, from a CPU `torch.Generator` seeded with `seed`.

    Drawn on the CPU so the same seed gives the same R on every device (move it afterwards).
    """
    if int(num_tokens) < 1 or int(channels) < 1:
        raise InputError(f"noise: need positive token/channel counts, got {num_tokens}x{channels}")
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    return torch.randn(int(num_tokens), int(channels), generator=gen, dtype=torch.float32)


def _check_init(init: str) -> None:
    if init not in INITS:
        raise InputError(f"--init: unknown init {init!r}, choose from {list(INITS)}")


def query_token_count(init: str, num_tokens: int, query_tokens: int | None = None) -> int:
    """Number Q of tokens to encode and invert for `init` with T = `num_tokens` latent tokens.

    0 for `random`, T for `inv`, T/2 (or `query_tokens`, 1 <= Q <= T) for `pad` and `interp`.
    `query_tokens` is ignored by `random` and `inv`.
    """
    _check_init(init)
    t = int(num_tokens)
    if t < 1:
        raise InputError(f"num_tokens: must be >= 1, got {num_tokens}")
    if init == "random":
        return 0
    if init == "inv":
        return t
    if query_tokens is not None:
        q = int(query_tokens)
        if not 1 <= q <= t:
            raise InputError(f"--query-tokens: must be in [1, {t}] (latent tokens), got {query_tokens}")
        return q
    if t % 2:
        raise InputError(f"num_tokens: --init {init} halves the tokens, need an even count, got {t}")
    return t // 2


def modulate(
    z_inv: torch.Tensor | None,
    alpha: torch.Tensor | None,
    noise: torch.Tensor,
    init: str,
) -> torch.Tensor:
    """z_inv [Q, C] | None, α [Q] | None, R [T, C] -> Z_noise [T, C] float32 (table above).

    `random` ignores z_inv; `inv` needs Q == T; `pad` and `interp` need 1 <= Q <= T; only `interp`
    uses α (values in [0, 1], required), the others ignore it.
    """
    _check_init(init)
    check_shape(noise, "[T, C]", "noise")
    r = noise.to(torch.float32)
    if not bool(torch.isfinite(r).all()):
        raise InputError("noise: contains NaN or infinite values")
    if init == "random":
        return r.clone()
    if z_inv is None:
        raise InputError(f"--init {init}: needs inverted tokens, got none")
    check_shape(z_inv, "[Q, C]", "z_inv")
    t, c = r.shape
    q = z_inv.shape[0]
    if z_inv.shape[1] != c:
        raise InputError(f"z_inv: has {z_inv.shape[1]} channels, noise has {c}")
    z = z_inv.to(device=r.device, dtype=torch.float32)
    if not bool(torch.isfinite(z).all()):
        raise InputError("z_inv: contains NaN or infinite values")
    if init == "inv":
        if q != t:
            raise InputError(f"z_inv: --init inv needs all {t} tokens inverted, got {q}")
        return z.clone()
    if not 1 <= q <= t:
        raise InputError(f"z_inv: needs 1..{t} tokens for --init {init}, got {q}")
    if init == "pad":
        head = z
    else:
        if alpha is None:
            raise InputError("alpha: --init interp needs a per-token alpha, got none")
        check_shape(alpha, "[Q]", "alpha")
        if alpha.shape[0] != q:
            raise InputError(f"alpha: length {alpha.shape[0]} != number of inverted tokens {q}")
        a = alpha.to(device=r.device, dtype=torch.float32)
        if not bool(torch.isfinite(a).all()) or bool((a < 0).any()) or bool((a > 1).any()):
            raise InputError("alpha: values must be finite and in [0, 1]")
        a = a[:, None]
        head = a.sqrt() * z + (1.0 - a).sqrt() * r[:q]
    return torch.cat([head, r[q:]], dim=0)
