"""FlowEdit: identity when the conditions agree, the exact transport of an analytic model (velocity
form vs the x1-difference variant), one batched forward per step, seeds, the target-only tail, NaN
reporting and frame masks."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from flowcore.base.errors import InputError, SamplingError
from flowcore.model.flow import Condition
from flowcore.model.flowedit import flowedit
from flowcore.model.transformer import FlowTransformer, make_config

torch.set_num_threads(1)

from flow_helpers import CountingModel, NaNAfter, make_cond, randomise  # noqa: E402




class PointMass(torch.nn.Module):
    """x1_hat = mu(S) whatever the state: the exact predictor when the data for skeleton S is the
    single motion mu(S) (here: the per-feature pattern S[k % d_skel])."""

    def __init__(self, D=6):
        super().__init__()
        self.dummy = torch.nn.Parameter(torch.zeros(()))
        self.cfg = SimpleNamespace(max_frames=64, d_feature=D)

    def forward(self, x, tau, text, text_mask, skel, frame_mask=None):
        idx = torch.arange(x.shape[-1]) % skel.shape[-1]
        return skel[:, None, idx].expand_as(x).clone()


@pytest.mark.parametrize("variant", ["velocity", "x1"])
def test_same_source_and_target_condition_returns_the_source(variant):
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg), std=0.2)
    cond = make_cond(cfg)
    x = torch.randn(2, 10, cfg.d_feature)
    out = flowedit(model, x, cond, cond, w_src=(1.0, 2.0), w_tgt=(1.0, 2.0), tau_min=0.1, steps=8, n_avg=2,
                   variant=variant)
    torch.testing.assert_close(out, x, atol=1e-5, rtol=0)
    # A different target does edit (the test can fail).
    other = Condition(cond.text, cond.text_mask, torch.randn_like(cond.skel))
    edited = flowedit(model, x, cond, other, w_src=(1.0, 2.0), w_tgt=(1.0, 2.0), tau_min=0.1, steps=8, variant=variant)
    assert (edited - x).abs().mean() > 1e-2


def test_velocity_form_transports_by_the_exact_difference_x1_variant_by_less():
    """For x1_hat = mu(S), Eq. flowedit_ode moves the source by exactly w (mu(S') - mu(S)) at tau = 1
    (Euler is exact here: the last step has 1 - tau = h), the x1-difference variant by
    (1 - tau_min) w (mu(S') - mu(S)). Retarget setting: null text on both branches."""
    model = PointMass(D=6)
    B, T, d_skel = 2, 5, 3
    g = torch.Generator().manual_seed(0)
    null_text = (torch.zeros(B, 1, 4), torch.zeros(B, 1, dtype=torch.bool))
    S, S2 = torch.randn(B, d_skel, generator=g), torch.randn(B, d_skel, generator=g)
    cs, ct = Condition(*null_text, S), Condition(*null_text, S2)
    x = torch.randn(B, T, 6, generator=g)
    w = 0.8  # the paper's retargeting skeleton guidance
    delta = w * (model(x, None, None, None, S2) - model(x, None, None, None, S))
    for tau_min, steps in [(0.1, 20), (0.35, 13)]:
        vel = flowedit(model, x, cs, ct, w_src=(w, 0.0), w_tgt=(w, 0.0), tau_min=tau_min, steps=steps)
        x1v = flowedit(model, x, cs, ct, w_src=(w, 0.0), w_tgt=(w, 0.0), tau_min=tau_min, steps=steps, variant="x1")
        torch.testing.assert_close(vel, x + delta, atol=1e-4, rtol=1e-4)
        torch.testing.assert_close(x1v, x + (1 - tau_min) * delta, atol=1e-4, rtol=1e-4)


def test_one_batched_forward_per_step_with_all_branches_and_draws():
    cfg = make_config("tiny")
    model = CountingModel(randomise(FlowTransformer(cfg), std=0.2))
    cs = make_cond(cfg, B=2)
    ct = Condition(cs.text.flip(0), cs.text_mask.flip(0), cs.skel)  # text edit
    x = torch.randn(2, 6, cfg.d_feature)
    flowedit(model, x, cs, ct, w_src=(1.0, 1.5), w_tgt=(1.0, 3.5), steps=5, n_avg=3)
    # w_skel = 1 -> v0 has weight 0: 2 branches x 2 conditions x 3 draws x B = 2 rows, one call a step.
    assert model.calls == [2 * 2 * 3 * 2] * 5
    model.calls.clear()
    flowedit(model, x, cs, ct, w_src=(0.8, 1.5), w_tgt=(0.8, 3.5), steps=4, tail_steps=2)
    assert model.calls == [3 * 2 * 2] * 2 + [3 * 2] * 2  # tail: target branches only


def test_seeds_reproduce_and_tail_changes_the_result():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg), std=0.2)
    cs = make_cond(cfg)
    ct = Condition(cs.text, cs.text_mask, torch.randn_like(cs.skel))
    x = torch.randn(2, 6, cfg.d_feature)
    kw = dict(tau_min=0.2, steps=6)
    a, b = flowedit(model, x, cs, ct, seed=5, **kw), flowedit(model, x, cs, ct, seed=5, **kw)
    assert torch.equal(a, b)
    assert not torch.allclose(a, flowedit(model, x, cs, ct, seed=6, **kw))
    tail = flowedit(model, x, cs, ct, seed=5, tail_steps=2, **kw)
    assert torch.isfinite(tail).all() and not torch.allclose(tail, a)


def test_frame_mask_keeps_padded_frames_and_valid_frames_ignore_them():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg), std=0.2)
    cs = make_cond(cfg, B=1)
    ct = Condition(cs.text, cs.text_mask, torch.randn_like(cs.skel))
    x = torch.randn(1, 10, cfg.d_feature)
    fm = torch.zeros(1, 10, dtype=torch.bool)
    fm[0, :7] = True
    a = flowedit(model, x, cs, ct, steps=4, frame_mask=fm)
    torch.testing.assert_close(a[:, 7:], x[:, 7:], atol=0, rtol=0)
    x2 = x.clone()
    x2[:, 7:] = 50.0
    b = flowedit(model, x2, cs, ct, steps=4, frame_mask=fm)
    # Same noise draws (the shape is the same), padded content changed: valid frames unchanged.
    torch.testing.assert_close(a[:, :7], b[:, :7], atol=1e-4, rtol=1e-4)


def test_nan_names_the_step_and_bad_options_raise():
    cfg = make_config("tiny")
    model = NaNAfter(randomise(FlowTransformer(cfg), std=0.2), tau_nan=0.55)
    cs = make_cond(cfg)
    x = torch.randn(2, 6, cfg.d_feature)
    # grid 0.1, 0.2, ..., 1.0 (9 steps): the step starting at tau = 0.6 is step 6.
    with pytest.raises(SamplingError, match="step 6/9") as exc:
        flowedit(model, x, cs, cs.null_text(), tau_min=0.1, steps=9)
    assert exc.value.step == 6
    for bad in (dict(tau_min=1.0), dict(steps=-1), dict(tail_steps=10, steps=5), dict(variant="sdedit"), dict(n_avg=0)):
        with pytest.raises(InputError):
            flowedit(model, x, cs, cs, **bad)


def test_zero_steps_is_the_zero_transport_point():
    """steps = 0 returns the source itself (what decodes to the Copy baseline for a retarget)."""
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg))
    cs = make_cond(cfg)
    x = torch.randn(2, 6, cfg.d_feature)
    assert torch.equal(flowedit(model, x, cs, cs.null_text(), steps=0), x)
