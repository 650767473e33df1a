"""Flow-matching ODE solvers, noise modulation and guidance (torch only; never imports models/)."""

from rpg_cli.flow.guidance import cfg_velocity, combine_guidance
from rpg_cli.flow.mapping import MAPPINGS, exp_alpha, linear_alpha, map_confidence, sigmoid_alpha
from rpg_cli.flow.noise_init import INITS, draw_noise, modulate, query_token_count
from rpg_cli.flow.solvers import (
    ORDERS,
    SolveResult,
    euler_step,
    invert,
    sample,
    solve,
    taylor_step,
    uniform_grid,
)
