"""Helpers shared by the flow and FlowEdit tests: random-weight models and random conditions."""

import torch

from flowcore.model.flow import Condition


def randomise(model, std=0.3, seed=0):
    """Overwrite every parameter with N(0, std^2) noise (the zero-init head would give zeros)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model.eval()


def make_cond(cfg, B=2, L=5, seed=1):
    """Random text states / skeleton vectors; row 0 has text padding after 3 tokens."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[0, 3:] = False
    return Condition(torch.randn(B, L, cfg.d_text, generator=g), mask, torch.randn(B, cfg.d_skel, generator=g))


class NaNAfter(torch.nn.Module):
    """Wraps a model so that its output is NaN from flow time `tau_nan` on (for NaN-detection tests)."""

    def __init__(self, inner, tau_nan):
        super().__init__()
        self.inner, self.cfg, self.tau_nan = inner, inner.cfg, tau_nan

    def forward(self, x, tau, *a, **k):
        out = self.inner(x, tau, *a, **k)
        return torch.where(tau[:, None, None] >= self.tau_nan, torch.full_like(out, float("nan")), out)


class CountingModel(torch.nn.Module):
    """Wraps a model and records the batch size of every forward call."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.cfg, self.calls = inner, inner.cfg, []

    def forward(self, x, *a, **k):
        self.calls.append(x.shape[0])
        return self.inner(x, *a, **k)


def in_double(model, cond):
    """The model and the condition in float64: batched and separate forwards then agree to ~1e-13, so
    comparisons of different batch layouts test the formula, not float32 reduction order (which differs
    by CPU: 4e-4 on some machines for the tiny model's random weights)."""
    return model.double(), Condition(cond.text.double(), cond.text_mask, cond.skel.double())


def f64_tol(ref):
    """Tolerance for float64 results of a few hundred multiply-adds per element: 1e6 eps of the largest
    magnitude involved (still ~1e-10 relative, six orders below float32's eps)."""
    return 1e6 * torch.finfo(torch.float64).eps * max(1.0, float(ref.detach().abs().max()))
