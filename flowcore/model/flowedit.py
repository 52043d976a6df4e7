"""FlowEdit transport (paper Eq. flowedit_ode; Kulikov et al. 2025): one inversion-free update for
text editing, retargeting and both at once.

With x the source motion, c_s / c_t the source / target conditions and their CFG weights, starting
from y = x at tau_min and stepping on the uniform grid tau_min = tau_0 < ... < tau_N = 1 (Euler):

    eps ~ N(0, I) (fresh each step; n_avg draws averaged)
    x~   = (1 - tau) eps + tau x                               noised source, Eq. flowedit_noisy_source
    dy   = v_CFG(y + x~ - x, tau; c_t, w_t) - v_CFG(x~, tau; c_s, w_s)
    y   += (tau_{i+1} - tau_i) dy

Both conditions' branches (and all noise draws) go through the model as ONE batched forward per step.
Uses (paper Sec. "Task instantiations"):
    text edit   c_s = (P, S),    c_t = (P', S)      paper: 100 steps, w_text 1.5 / 3.5, w_skel 1 / 1, tau_min ~0.1
    retarget    c_s = (null, S), c_t = (null, S')   paper: 100 steps, w_skel 0.8, start step 5..40
    both        c_s = (P, S),    c_t = (P', S')

The paper's "start step k of a 100-step integrator" is tau_min = k / 100 with steps = 100 - k here
(the grid spans [tau_min, 1]).

tail_steps = FlowEdit's n_min: the last `tail_steps` grid steps are plain target-conditioned sampling
started from z = y + x~ - x (fresh noise), and z is returned.

variant:
  "velocity" (paper)  the update above. For a model whose x1_hat ignores the state (x1_hat = mu(c)),
                      it moves the source by exactly mu(c_t) - mu(c_s) (the (y - x) / (1 - tau) term
                      pulls y back onto the edit), see tests/test_flowedit.py.
  "x1"                the x1-difference variant of a public reimplementation:
                      dy = x1_CFG(y + x~ - x; c_t) - x1_CFG(x~; c_s), i.e. the velocity difference
                      times (1 - tau) without the restoring term; for the model above it moves the
                      source by (1 - tau_min) (mu(c_t) - mu(c_s)) - a weaker edit at equal settings.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from flowcore.base.defaults import EDIT, VARIANTS  # VARIANTS: ("velocity", "x1"), the one list
from flowcore.base.errors import InputError
from flowcore.model.flow import (
    Condition,
    GuidedQuery,
    check_finite,
    eval_mode,
    guided_x1_many,
    noise,
    velocity,
)


def flowedit(model: torch.nn.Module, x_src: torch.Tensor, cond_src: Condition, cond_tgt: Condition,
             w_src: tuple[float, float] = (EDIT.w_skel, EDIT.w_src), w_tgt: tuple[float, float] = (EDIT.w_skel, EDIT.w_tgt),
             tau_min: float = EDIT.tau_min, steps: int = EDIT.steps, n_avg: int = EDIT.n_avg,
             tail_steps: int = EDIT.tail_steps, seed: int = EDIT.seed,
             variant: str = "velocity", frame_mask: torch.Tensor | None = None,
             progress: Callable[[int, int], None] | None = None, window_overlap: int | None = None,
             generator: torch.Generator | None = None) -> torch.Tensor:
    """Transport x_src [B, T, D] (normalised features) from cond_src to cond_tgt; returns x_tgt
    [B, T, D]. w_src / w_tgt = (w_skel, w_text) for the source / target CFG (Eq. v_multi_cfg).
    tau_min in [0, 1): smaller = stronger edit. frame_mask [B, T] (True = valid) for padded batches;
    padded frames are returned unchanged; steps = 0 returns x_src (the zero-transport point, which
    decodes to the Copy baseline for a retarget). Raises SamplingError naming the step on NaN/inf."""
    if variant not in VARIANTS:
        raise InputError(f"unknown FlowEdit variant {variant!r}; expected one of {', '.join(VARIANTS)}")
    if not 0.0 <= tau_min < 1.0:
        raise InputError(f"tau_min must be in [0, 1), got {tau_min}")
    if steps < 0 or n_avg < 1 or not 0 <= tail_steps <= steps:
        raise InputError(f"need steps >= 0, n_avg >= 1 and 0 <= tail_steps <= steps; got steps={steps}, "
                         f"n_avg={n_avg}, tail_steps={tail_steps}")
    if cond_src.batch != x_src.shape[0] or cond_tgt.batch != x_src.shape[0]:
        raise ValueError(f"conditions must have the source's batch size {x_src.shape[0]}")
    device = next(model.parameters()).device
    B, T, D = x_src.shape
    x = x_src.to(device=device, dtype=torch.float32)
    cs, ct = cond_src.to(device), cond_tgt.to(device)
    fm = None if frame_mask is None else frame_mask.to(device=device, dtype=torch.bool)
    gen = generator if generator is not None else torch.Generator(device="cpu").manual_seed(int(seed))
    (ws_skel, ws_text), (wt_skel, wt_text) = w_src, w_tgt
    grid = torch.linspace(tau_min, 1.0, steps + 1, dtype=torch.float64).tolist()
    n_edit = steps - tail_steps
    y = x.clone()
    z = None  # target-only state of the tail phase

    with eval_mode(model):
        for i in range(steps):
            t, h = grid[i], grid[i + 1] - grid[i]
            tau = torch.full((B,), t, dtype=torch.float32, device=device)
            if i < n_edit:
                eps = noise((n_avg, B, T, D), 0, gen).to(device)  # [n_avg, B, T, D]
                queries = []
                for k in range(n_avg):
                    xs = (1 - t) * eps[k] + t * x  # [B, T, D] noised source
                    xt = xs + (y - x)  # [B, T, D] target state on the shared noise (y - x: the edit so far)
                    queries += [GuidedQuery(xt, tau, ct, wt_text, wt_skel, fm),
                                GuidedQuery(xs, tau, cs, ws_text, ws_skel, fm)]
                out = guided_x1_many(model, queries, window_overlap=window_overlap)  # one forward
                dy = torch.zeros_like(y)
                for k in range(n_avg):
                    x1_t, x1_s = out[2 * k], out[2 * k + 1]
                    if variant == "velocity":
                        dy += velocity(x1_t, queries[2 * k].x, tau) - velocity(x1_s, queries[2 * k + 1].x, tau)
                    else:
                        dy += x1_t - x1_s
                y = y + h * dy / n_avg
                check_finite(y, i + 1, steps, grid[i + 1], what="FlowEdit")
            else:
                if z is None:  # enter the target-only tail (FlowEdit's n_min phase)
                    xs = (1 - t) * noise((B, T, D), 0, gen).to(device) + t * x
                    z = xs + (y - x)
                x1 = guided_x1_many(model, [GuidedQuery(z, tau, ct, wt_text, wt_skel, fm)],
                                    window_overlap=window_overlap)[0]
                z = z + h * velocity(x1, z, tau)
                check_finite(z, i + 1, steps, grid[i + 1], what="FlowEdit (tail)")
            if progress is not None:
                progress(i + 1, steps)
    out_x = (y if z is None else z).clone()
    if fm is not None:
        out_x = torch.where(fm[..., None], out_x, x)
    return out_x
