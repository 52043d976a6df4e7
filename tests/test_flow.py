"""Sampling: velocity conversion, multi-condition CFG (one batched forward, branch skipping, agreement
with separate forwards), solver convergence on an analytic flow, seeds, NaN reporting, frame masks,
windows for long sequences, and a tiny model trained here on synthetic data."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from flowcore.base.errors import InputError, SamplingError
from flowcore.model.flow import (
    SOLVERS,
    Condition,
    cfg_velocity,
    cfg_x1,
    model_evaluations,
    noise,
    sample,
    velocity,
    window_starts,
)
from flowcore.model.transformer import FlowTransformer, make_config

torch.set_num_threads(1)

from flow_helpers import CountingModel, NaNAfter, f64_tol, in_double, make_cond, randomise  # noqa: E402


@pytest.fixture(autouse=True)
def _seed_global_rng():
    """Inputs drawn with torch.randn are the same whatever ran before (tolerances are tight)."""
    torch.manual_seed(0)




class GaussianFlow(torch.nn.Module):
    """The exact x1-predictor for data x1 ~ N(mu, sigma^2 I) under x_tau = (1 - tau) x0 + tau x1:
    E[x1 | x_tau] = mu + tau sigma^2 / s^2 (x_tau - tau mu), s^2 = tau^2 sigma^2 + (1 - tau)^2.
    Its flow maps x0 to mu + sigma x0 exactly, so solver errors are measurable. mu comes from the
    skeleton condition (mu = mean of S), so CFG and conditions act on it."""

    def __init__(self, D=6, sigma=0.5, max_frames=64):
        super().__init__()
        self.dummy = torch.nn.Parameter(torch.zeros(()))
        self.sigma = sigma
        self.cfg = SimpleNamespace(max_frames=max_frames, d_feature=D)

    def forward(self, x, tau, text, text_mask, skel, frame_mask=None):
        t = tau.double()[:, None, None]
        mu = skel.double().mean(-1)[:, None, None]
        s2 = t ** 2 * self.sigma ** 2 + (1 - t) ** 2
        return (mu + t * self.sigma ** 2 / s2 * (x.double() - t * mu)).float()


def test_velocity_clamps_tau():
    x1, x = torch.ones(1, 2, 3), torch.zeros(1, 2, 3)
    torch.testing.assert_close(velocity(x1, x, torch.tensor([0.5])), torch.full((1, 2, 3), 2.0))
    torch.testing.assert_close(velocity(x1, x, 1.0), torch.full((1, 2, 3), 1000.0), rtol=1e-4, atol=0)


def test_cfg_unit_weights_equal_the_conditional_branch():
    cfg = make_config("tiny")
    model, cond = in_double(randomise(FlowTransformer(cfg)), make_cond(cfg))
    x, tau = torch.randn(2, 9, cfg.d_feature, dtype=torch.float64), torch.tensor([0.3, 0.8], dtype=torch.float64)
    with torch.no_grad():
        direct = model(x, tau, cond.text, cond.text_mask, cond.skel)
        # All three branches evaluated (no skipping): the combination must reduce to v_ts.
        x1 = cfg_x1(model, x, tau, cond, w_text=1.0, w_skel=1.0, skip_zero_branches=False)
        v = cfg_velocity(model, x, tau, cond, w_text=1.0, w_skel=1.0, skip_zero_branches=False)
    want_v = velocity(direct, x, tau)
    torch.testing.assert_close(x1, direct, atol=f64_tol(direct), rtol=0)
    torch.testing.assert_close(v, want_v, atol=f64_tol(want_v), rtol=0)


def test_cfg_formula_batched_equals_three_separate_forwards():
    cfg = make_config("tiny")
    model, cond = in_double(randomise(FlowTransformer(cfg)), make_cond(cfg))
    x, tau = torch.randn(2, 9, cfg.d_feature, dtype=torch.float64), torch.tensor([0.2, 0.6], dtype=torch.float64)
    w_text, w_skel = 2.0, 0.5
    with torch.no_grad():
        null_text = torch.zeros_like(cond.text_mask)
        x10 = model(x, tau, cond.text, null_text, torch.zeros_like(cond.skel))
        x1s = model(x, tau, cond.text, null_text, cond.skel)
        x1ts = model(x, tau, cond.text, cond.text_mask, cond.skel)
        v0, vs, vts = (velocity(a, x, tau) for a in (x10, x1s, x1ts))
        expected = v0 + w_skel * (vs - v0) + w_text * (vts - vs)  # Eq. v_multi_cfg
        batched = cfg_velocity(model, x, tau, cond, w_text, w_skel)
        separate = cfg_velocity(model, x, tau, cond, w_text, w_skel, batched=False)
    # Guidance amplifies the branch errors by |1 - w_skel| + |w_skel - w_text| + |w_text| = 4 (in f64_tol's margin).
    torch.testing.assert_close(batched, expected, atol=f64_tol(expected), rtol=0)
    torch.testing.assert_close(batched, separate, atol=f64_tol(expected), rtol=0)
    assert not torch.allclose(batched, vts, atol=1e-2)  # guidance really changes the field


@pytest.mark.parametrize("w_text,w_skel,rows", [(2.0, 0.5, 3), (0.0, 0.5, 2), (2.0, 1.0, 2), (1.0, 1.0, 1), (0.0, 0.0, 1)])
def test_cfg_is_one_forward_with_only_the_needed_branches(w_text, w_skel, rows):
    cfg = make_config("tiny")
    model = CountingModel(randomise(FlowTransformer(cfg)))
    cond = make_cond(cfg, B=2)
    with torch.no_grad():
        cfg_velocity(model, torch.randn(2, 7, cfg.d_feature), torch.tensor([0.1, 0.5]), cond, w_text, w_skel)
    assert model.calls == [rows * 2]
    model.calls.clear()
    with torch.no_grad():
        cfg_velocity(model, torch.randn(2, 7, cfg.d_feature), torch.tensor([0.1, 0.5]), cond, w_text, w_skel,
                     skip_zero_branches=False)
    assert model.calls == [3 * 2]


def test_solvers_converge_on_the_analytic_gaussian_flow():
    model = GaussianFlow()
    B, T, D = 2, 4, 6
    skel = torch.full((B, 3), 1.5)
    cond = Condition(torch.zeros(B, 1, 4), torch.zeros(B, 1, dtype=torch.bool), skel)
    x0 = noise((B, T, D), 0)
    exact = 1.5 + model.sigma * x0
    err = {}
    for solver in SOLVERS:
        for steps in (10, 20):
            for last in ("x1", "solver"):
                x = sample(model, cond, T, solver=solver, steps=steps, w_text=1.0, w_skel=1.0, x0=x0, last_step=last)
                err[solver, steps, last] = float((x - exact).abs().max())
    # Euler is first order; RK4 is far more accurate at the same step count.
    assert 1.7 < err["euler", 10, "x1"] / err["euler", 20, "x1"] < 2.3
    assert err["rk4", 20, "x1"] < err["euler", 20, "x1"] / 10
    assert err["heun", 20, "x1"] < err["euler", 20, "x1"] / 10
    # Evaluating the clamped velocity at tau = 1 (the paper-literal last stage) costs RK4 its order:
    # the default last_step="x1" is several times more accurate.
    assert err["rk4", 20, "x1"] < err["rk4", 20, "solver"] / 2
    assert model_evaluations("rk4", 20) == 4 * 19 + 1


def test_seeds_are_bit_identical_and_distinct():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg), std=0.1)
    cond = make_cond(cfg)
    a = sample(model, cond, 8, solver="heun", steps=4, seed=3)
    b = sample(model, cond, 8, solver="heun", steps=4, seed=3)
    c = sample(model, cond, 8, solver="heun", steps=4, seed=4)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    g = torch.Generator().manual_seed(3)
    assert torch.equal(sample(model, cond, 8, solver="heun", steps=4, generator=g), a)


def test_nan_in_sampling_names_the_step():
    cfg = make_config("tiny")
    model = NaNAfter(randomise(FlowTransformer(cfg), std=0.1), tau_nan=0.5)
    with pytest.raises(SamplingError, match=r"step 6/10") as exc:
        sample(model, make_cond(cfg), 8, solver="euler", steps=10)
    assert exc.value.step == 6


def test_padded_frames_are_ignored_and_zeroed():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg), std=0.1)
    cond = make_cond(cfg, B=1)
    x0 = noise((1, 12, cfg.d_feature), 0)
    fm = torch.zeros(1, 12, dtype=torch.bool)
    fm[0, :8] = True
    padded = sample(model, cond, 12, frame_mask=fm, steps=3, solver="rk4", x0=x0)
    short = sample(model, cond, 8, steps=3, solver="rk4", x0=x0[:, :8])
    # sample() runs in float32: allow 1e3 eps of the output magnitude (measured 2.4e-7 at 0.5, 250x margin).
    tol = 1e3 * torch.finfo(torch.float32).eps * float(short.abs().max())
    torch.testing.assert_close(padded[:, :8], short, atol=tol, rtol=0)
    assert torch.count_nonzero(padded[:, 8:]) == 0


def test_long_sequences_raise_or_use_blended_windows():
    model = GaussianFlow(max_frames=16)
    full_window = GaussianFlow(max_frames=64)
    B, T = 1, 40
    cond = Condition(torch.zeros(B, 1, 4), torch.zeros(B, 1, dtype=torch.bool), torch.ones(B, 3))
    with pytest.raises(InputError, match="exceed the model window of 16 frames"):
        sample(model, cond, T, steps=4)
    assert window_starts(40, 16, 4) == [0, 12, 24]
    # A per-frame model gives the same result windowed or not: the blending is a partition of unity.
    a = sample(model, cond, T, steps=5, solver="rk4", window_overlap=4)
    b = sample(full_window, cond, T, steps=5, solver="rk4")
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    cfg = make_config("tiny", max_frames=16)
    tm = randomise(FlowTransformer(cfg), std=0.1)
    out = sample(tm, make_cond(cfg, B=1), 40, steps=2, window_overlap=4)
    assert out.shape == (1, 40, cfg.d_feature) and torch.isfinite(out).all()


def test_bad_arguments_raise_input_errors():
    model = GaussianFlow()
    cond = Condition(torch.zeros(1, 1, 4), torch.zeros(1, 1, dtype=torch.bool), torch.ones(1, 3))
    with pytest.raises(InputError, match="unknown solver"):
        sample(model, cond, 8, solver="dopri5")
    with pytest.raises(InputError, match="steps"):
        sample(model, cond, 8, steps=0)


def test_tiny_model_trained_here_generates_its_conditional_targets():
    """Train the tiny transformer for a few hundred steps (x1-prediction MSE, condition dropout
    p_both = p_text = 0.1) on synthetic data whose clean motion is a fixed pattern chosen by the
    skeleton vector plus a shift chosen by the text; sampling must then reproduce the pattern of the
    requested conditions (and not the other conditions'), with and without CFG."""
    torch.manual_seed(0)
    cfg = make_config("tiny", dropout=0.0, d_feature=12, d_text=16)
    model = FlowTransformer(cfg)
    T, D, B = 4, cfg.d_feature, 16
    g = torch.Generator().manual_seed(0)
    patterns = torch.randn(2, T, D, generator=g)  # by skeleton
    shifts = 0.5 * torch.randn(2, T, D, generator=g)  # by text
    skels = torch.randn(2, cfg.d_skel, generator=g)
    texts = torch.randn(2, 3, cfg.d_text, generator=g)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    model.train()
    for _ in range(500):
        si = torch.randint(0, 2, (B,), generator=g)
        ti = torch.randint(0, 2, (B,), generator=g)
        x1 = patterns[si] + shifts[ti]
        x0 = torch.randn(B, T, D, generator=g)
        tau = torch.rand(B, generator=g)
        xt = (1 - tau)[:, None, None] * x0 + tau[:, None, None] * x1
        r = torch.rand(B, generator=g)
        drop_both, drop_text = r < 0.1, r < 0.2
        tmask = torch.ones(B, 3, dtype=torch.bool) & ~drop_text[:, None]
        skel = skels[si] * (~drop_both)[:, None]
        loss = (model(xt, tau, texts[ti], tmask, skel) - x1).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    cond = Condition(texts[[0, 1]], torch.ones(2, 3, dtype=torch.bool), skels[[1, 0]])
    target = torch.stack([patterns[1] + shifts[0], patterns[0] + shifts[1]])
    for w_text, w_skel in [(1.0, 1.0), (2.0, 1.0)]:
        out = sample(model, cond, T, solver="rk4", steps=10, w_text=w_text, w_skel=w_skel, seed=1)
        mse = float((out - target).pow(2).mean())
        other = float((out - target.flip(0)).pow(2).mean())  # the other conditions' targets
        assert mse < 0.3 * float(target.var()), (w_text, w_skel, mse)
        assert mse < 0.15 * other, (w_text, w_skel, mse, other)
