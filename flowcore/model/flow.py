"""Rectified-flow sampling (paper Sec. "Rectified Flow Matching"): target-to-velocity conversion,
residual multi-condition classifier-free guidance, Euler / Heun / RK4 on a uniform grid.

Time runs from tau = 0 (noise, x0 ~ N(0, I)) to tau = 1 (data); x_tau = (1 - tau) x0 + tau x1. The
network predicts x1_hat, converted to a velocity with Eq. rf_target_to_velocity:
    v = (x1_hat - x_tau) / (1 - min(tau, 0.999)).
Guidance (Eq. v_multi_cfg), branches v0 = (null text, null skeleton), v_s = (null text, S),
v_ts = (P, S):  v = v0 + w_skel (v_s - v0) + w_text (v_ts - v_s).
Because v is affine in x1_hat and the weights (1 - w_skel, w_skel - w_text, w_text) sum to one, the
same combination of the x1_hat predictions gives the guided x1_hat, and v(guided x1_hat) = guided v.
Branches whose weight is zero are not evaluated (w_text = 0 drops v_ts; w_skel = 1 drops v0, so the
paper's setting w_text = 2, w_skel = 1 needs 2B rows, not 3B); the rest run as ONE batched forward.

Everything here works in the normalised feature space of the model; [B, T, D] tensors.

Sequences longer than the model window (cfg.max_frames): `sample(..., window_overlap=K)` runs the
model on overlapping windows of max_frames frames (stride max_frames - K) at every solver stage and
blends the x1_hat predictions per frame with trapezoidal weights (MultiDiffusion, Bar-Tal et al. 2023).
Caveat: the model was trained on windows whose first frame is canonicalised (faces +Z at the origin);
later windows see mid-sequence headings, which is slightly out of distribution for the absolute
x_ret channels. Without window_overlap a longer request raises InputError.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import torch

from flowcore.base.errors import InputError, SamplingError

TAU_MAX = 0.999  # paper: tau clamped to at most 0.999 in the velocity conversion
SOLVERS = ("euler", "heun", "rk4")


def velocity(x1_hat: torch.Tensor, x_tau: torch.Tensor, tau: torch.Tensor | float) -> torch.Tensor:
    """Eq. rf_target_to_velocity: (x1_hat - x_tau) / (1 - tau), tau clamped to <= 0.999.
    x1_hat, x_tau [B, T, D]; tau [B] or a float."""
    tau = torch.as_tensor(tau, dtype=x_tau.dtype, device=x_tau.device).clamp(max=TAU_MAX)
    if tau.ndim == 1:
        tau = tau[:, None, None]  # [B, 1, 1]
    return (x1_hat - x_tau) / (1 - tau)


#################################################################################
#                                 Conditions                                    #
#################################################################################


@dataclass
class Condition:
    """The conditions of a batch: text states [B, L, d_text] with mask [B, L] (True = token) and the
    normalised skeleton vector S [B, d_skel]. Null text = all padding; null skeleton = zeros."""

    text: torch.Tensor
    text_mask: torch.Tensor
    skel: torch.Tensor

    def __post_init__(self) -> None:
        B = self.skel.shape[0]
        if self.text.ndim != 3 or self.text_mask.shape != self.text.shape[:2] or self.text.shape[0] != B:
            raise ValueError(f"inconsistent condition shapes: text {tuple(self.text.shape)}, "
                             f"text_mask {tuple(self.text_mask.shape)}, skel {tuple(self.skel.shape)}")

    @property
    def batch(self) -> int:
        return self.skel.shape[0]

    @classmethod
    def from_prompts(cls, encoder, prompts: Sequence[str], skel: torch.Tensor) -> Condition:
        """Encode prompts ("" = null text) with a flowcore.model.textenc encoder; skel [B, d_skel] or [d_skel]
        (broadcast to the batch)."""
        text, mask = encoder.encode(list(prompts))
        skel = torch.as_tensor(skel, dtype=torch.float32)
        if skel.ndim == 1:
            skel = skel.expand(len(prompts), -1)
        return cls(text, mask, skel.contiguous())

    def null_text(self) -> Condition:
        """Same skeleton, text replaced by padding."""
        return Condition(torch.zeros_like(self.text), torch.zeros_like(self.text_mask), self.skel)

    def null_skel(self) -> Condition:
        """Same text, skeleton replaced by the zero (normalised) vector."""
        return Condition(self.text, self.text_mask, torch.zeros_like(self.skel))

    def to(self, device: torch.device | str) -> Condition:
        return Condition(self.text.to(device), self.text_mask.to(device), self.skel.to(device))

    @staticmethod
    def cat(conds: Sequence[Condition]) -> Condition:
        """Concatenate along the batch, padding text to the longest L."""
        L = max(c.text.shape[1] for c in conds)

        def pad(t: torch.Tensor) -> torch.Tensor:
            if t.shape[1] == L:
                return t
            shape = (t.shape[0], L - t.shape[1]) + tuple(t.shape[2:])
            return torch.cat([t, torch.zeros(shape, dtype=t.dtype, device=t.device)], dim=1)

        return Condition(torch.cat([pad(c.text) for c in conds]), torch.cat([pad(c.text_mask) for c in conds]),
                         torch.cat([c.skel for c in conds]))

    def repeat(self, n: int) -> Condition:
        """Each row repeated n times consecutively ([B] -> [B * n], row-major like repeat_interleave)."""
        return Condition(self.text.repeat_interleave(n, 0), self.text_mask.repeat_interleave(n, 0),
                         self.skel.repeat_interleave(n, 0))


def cfg_coefficients(w_text: float, w_skel: float) -> tuple[float, float, float]:
    """Weights of (v0, v_s, v_ts) in Eq. v_multi_cfg: (1 - w_skel, w_skel - w_text, w_text)."""
    return 1.0 - w_skel, w_skel - w_text, w_text


@dataclass
class GuidedQuery:
    """One guided evaluation: state x [B, T, D] at flow time tau [B] under cond with weights."""

    x: torch.Tensor
    tau: torch.Tensor
    cond: Condition
    w_text: float
    w_skel: float
    frame_mask: torch.Tensor | None = None


def guided_x1_many(model: torch.nn.Module, queries: Sequence[GuidedQuery], skip_zero_branches: bool = True,
                   batched: bool = True, window_overlap: int | None = None) -> list[torch.Tensor]:
    """Guided x1_hat for several queries, all branches of all queries in ONE forward (batched=True) or
    one forward per branch (batched=False, for comparison). Returns one [B, T, D] per query."""
    rows: list[tuple[int, float, torch.Tensor, torch.Tensor, Condition, torch.Tensor | None]] = []
    for qi, q in enumerate(queries):
        c0, cs, cts = cfg_coefficients(q.w_text, q.w_skel)
        null = q.cond.null_text()
        branches = [(c0, null.null_skel()), (cs, null), (cts, q.cond)]
        for coef, cond in branches:
            if coef == 0.0 and skip_zero_branches:
                continue
            rows.append((qi, coef, q.x, q.tau, cond, q.frame_mask))
    if not rows:  # all weights zero is impossible (they sum to one), kept for safety
        raise ValueError("no guidance branch has a non-zero weight")

    def forward(sel: list[int]) -> torch.Tensor:
        x = torch.cat([rows[i][2] for i in sel])  # [R*B, T, D]
        tau = torch.cat([rows[i][3] for i in sel])  # [R*B]
        cond = Condition.cat([rows[i][4] for i in sel])
        masks = [rows[i][5] for i in sel]
        fm = None if all(m is None for m in masks) else torch.cat(
            [m if m is not None else torch.ones(r[2].shape[:2], dtype=torch.bool, device=r[2].device)
             for m, r in zip(masks, (rows[i] for i in sel))])
        return model_x1(model, x, tau, cond, fm, window_overlap)

    if batched:
        out = forward(list(range(len(rows))))
        sizes = [r[2].shape[0] for r in rows]
        parts = list(out.split(sizes))
    else:
        parts = [forward([i]) for i in range(len(rows))]
    result: list[torch.Tensor | None] = [None] * len(queries)
    for (qi, coef, *_), p in zip(rows, parts):
        result[qi] = coef * p if result[qi] is None else result[qi] + coef * p
    return result  # type: ignore[return-value]


def cfg_x1(model: torch.nn.Module, x: torch.Tensor, tau: torch.Tensor, cond: Condition, w_text: float,
           w_skel: float, frame_mask: torch.Tensor | None = None, **kw) -> torch.Tensor:
    """Guided clean-target prediction (the CFG combination applied to x1_hat) [B, T, D]."""
    return guided_x1_many(model, [GuidedQuery(x, tau, cond, w_text, w_skel, frame_mask)], **kw)[0]


def cfg_velocity(model: torch.nn.Module, x: torch.Tensor, tau: torch.Tensor, cond: Condition, w_text: float,
                 w_skel: float, frame_mask: torch.Tensor | None = None, **kw) -> torch.Tensor:
    """Eq. v_multi_cfg: v0 + w_skel (v_s - v0) + w_text (v_ts - v_s) at state x [B, T, D], tau [B].
    Keywords: skip_zero_branches, batched (see guided_x1_many), window_overlap."""
    return velocity(cfg_x1(model, x, tau, cond, w_text, w_skel, frame_mask, **kw), x, tau)


#################################################################################
#                         Windows for long sequences                            #
#################################################################################


def window_starts(T: int, W: int, overlap: int) -> list[int]:
    """Start frames of windows of W frames covering [0, T) with at least `overlap` shared frames."""
    if T <= W:
        return [0]
    stride = W - overlap
    starts = list(range(0, T - W, stride)) + [T - W]
    return starts


def window_weights(W: int, overlap: int) -> torch.Tensor:
    """[W] trapezoid: ramps over `overlap` frames at both ends, 1 in the middle (never zero)."""
    t = torch.arange(W, dtype=torch.float32)
    ramp = (torch.minimum(t + 1, W - t) / (overlap + 1)).clamp(max=1.0)
    return ramp


def model_x1(model: torch.nn.Module, x: torch.Tensor, tau: torch.Tensor, cond: Condition,
             frame_mask: torch.Tensor | None, window_overlap: int | None = None) -> torch.Tensor:
    """x1_hat [B, T, D] from one forward; for T > max_frames, blended over overlapping windows
    (all windows of all rows in one forward)."""
    W = model.cfg.max_frames
    B, T, D = x.shape
    if T <= W:
        return model(x, tau, cond.text, cond.text_mask, cond.skel, frame_mask)
    if window_overlap is None:
        raise InputError(f"{T} frames exceed the model window of {W} frames; shorten the request or pass "
                         f"a window overlap (e.g. --window-overlap {W // 4}) to blend overlapping windows")
    if not 0 < window_overlap < W:
        raise InputError(f"window overlap must be in 1..{W - 1} frames, got {window_overlap}")
    starts = window_starts(T, W, window_overlap)
    n = len(starts)
    xw = torch.stack([x[:, s: s + W] for s in starts], dim=1).reshape(B * n, W, D)  # [B*n, W, D]
    fm = None if frame_mask is None else torch.stack([frame_mask[:, s: s + W] for s in starts], 1).reshape(B * n, W)
    out = model(xw, tau.repeat_interleave(n), cond.text.repeat_interleave(n, 0),
                cond.text_mask.repeat_interleave(n, 0), cond.skel.repeat_interleave(n, 0), fm)  # [B*n, W, D]
    out = out.view(B, n, W, D)
    w = window_weights(W, window_overlap).to(x)  # [W]
    acc = torch.zeros_like(x)  # [B, T, D]
    norm = torch.zeros(T, dtype=x.dtype, device=x.device)  # [T]
    for i, s in enumerate(starts):
        acc[:, s: s + W] += out[:, i] * w[:, None]
        norm[s: s + W] += w
    return acc / norm[None, :, None]


#################################################################################
#                                  Sampling                                     #
#################################################################################


@contextlib.contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Dropout off and no autograd for the duration; restores the training flag afterwards."""
    was = model.training
    model.eval()
    try:
        with torch.inference_mode():
            yield
    finally:
        model.train(was)


def check_finite(x: torch.Tensor, step: int, steps: int, tau: float, what: str = "sampling") -> None:
    if not torch.isfinite(x).all():
        raise SamplingError(f"{what} produced non-finite values (NaN/inf) at step {step}/{steps} "
                            f"(tau = {tau:.4f}); check the checkpoint and the guidance weights", step=step)


def noise(shape: Sequence[int], seed: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Standard normal noise from a CPU generator: bit-identical for a seed on a given machine."""
    g = generator if generator is not None else torch.Generator(device="cpu").manual_seed(int(seed))
    return torch.randn(tuple(shape), generator=g, dtype=torch.float32)


def validate_sampling_args(solver: str, steps: int) -> None:
    if solver not in SOLVERS:
        raise InputError(f"unknown solver {solver!r}; expected one of {', '.join(SOLVERS)}")
    if int(steps) < 1:
        raise InputError(f"steps must be >= 1, got {steps}")


def sample(model: torch.nn.Module, cond: Condition, n_frames: int, *, frame_mask: torch.Tensor | None = None,
           solver: str = "rk4", steps: int = 100, w_text: float = 2.0, w_skel: float = 1.0, seed: int = 0,
           generator: torch.Generator | None = None, progress: Callable[[int, int], None] | None = None,
           last_step: str = "x1", window_overlap: int | None = None, x0: torch.Tensor | None = None,
           batched: bool = True) -> torch.Tensor:
    """Generate x [B, n_frames, D] (normalised features) by integrating the guided velocity from
    tau = 0 to 1 on a uniform grid of `steps` intervals (paper: rk4, 100, w_text 2.0, w_skel 1.0).

    last_step="x1" (default): the final interval [1 - h, 1] is the jump x <- guided x1_hat(x, 1 - h),
      which equals an Euler step there (1 - tau = h) and never evaluates the model at tau = 1, where
      the clamped velocity (x1_hat - x) / 0.001 is ~0 once x has reached the data and Heun/RK4 stages
      would be biased by O(h). "solver": use the solver's stages on the last interval as well, with the
      paper's clamp.
    frame_mask [B, n_frames] (True = valid): padded frames are ignored by attention and zeroed on output.
    seed/generator: noise x0 comes from a CPU torch.Generator, so a seed is bit-identical on a machine.
    progress(step, steps) is called after every step. Raises SamplingError naming the step on NaN/inf.
    """
    validate_sampling_args(solver, steps)
    if last_step not in ("x1", "solver"):
        raise InputError(f"last_step must be 'x1' or 'solver', got {last_step!r}")
    W = model.cfg.max_frames
    if n_frames < 1:
        raise InputError(f"the number of frames must be >= 1, got {n_frames}")
    if n_frames > W and window_overlap is None:
        raise InputError(f"{n_frames} frames exceed the model window of {W} frames ({W / 30:.1f} s at 30 fps); "
                         f"request at most {W} frames or pass a window overlap (e.g. {W // 4}) to blend windows")
    device = next(model.parameters()).device
    B, D = cond.batch, model.cfg.d_feature
    cond = cond.to(device)
    if frame_mask is not None:
        frame_mask = frame_mask.to(device=device, dtype=torch.bool)
        if frame_mask.shape != (B, n_frames):
            raise ValueError(f"frame_mask must be [{B}, {n_frames}], got {tuple(frame_mask.shape)}")
    if x0 is not None and tuple(x0.shape) != (B, n_frames, D):
        raise ValueError(f"x0 must be [{B}, {n_frames}, {D}], got {tuple(x0.shape)}")
    x = (noise((B, n_frames, D), seed, generator) if x0 is None else x0.float().clone()).to(device)
    h = 1.0 / steps

    def v(x_: torch.Tensor, t: float) -> torch.Tensor:
        tau = torch.full((B,), t, dtype=torch.float32, device=device)
        return cfg_velocity(model, x_, tau, cond, w_text, w_skel, frame_mask, batched=batched,
                            window_overlap=window_overlap)

    with eval_mode(model):
        for i in range(steps):
            t = i * h
            if i == steps - 1 and last_step == "x1":
                tau = torch.full((B,), t, dtype=torch.float32, device=device)
                x = cfg_x1(model, x, tau, cond, w_text, w_skel, frame_mask, batched=batched,
                           window_overlap=window_overlap)
            elif solver == "euler":
                x = x + h * v(x, t)
            elif solver == "heun":
                k1 = v(x, t)
                k2 = v(x + h * k1, t + h)
                x = x + 0.5 * h * (k1 + k2)
            else:  # rk4
                k1 = v(x, t)
                k2 = v(x + 0.5 * h * k1, t + 0.5 * h)
                k3 = v(x + 0.5 * h * k2, t + 0.5 * h)
                k4 = v(x + h * k3, t + h)
                x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            check_finite(x, i + 1, steps, t + h)
            if progress is not None:
                progress(i + 1, steps)
    if frame_mask is not None:
        x = x * frame_mask[..., None]
    return x.clone()


def model_evaluations(solver: str, steps: int, last_step: str = "x1") -> int:
    """Number of guided evaluations sample() makes (each = one batched forward)."""
    per = {"euler": 1, "heun": 2, "rk4": 4}[solver]
    return per * (steps - 1) + 1 if last_step == "x1" else per * steps
