"""FlowTransformer: shapes, masks, zero-init head, the joint-attention ablation switch, attention
implementations, and the paper configuration (instantiates, runs, parameter count vs the paper's 58M)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from flowcore.model.transformer import (
    ADALN_MODES,
    PRESETS,
    FlowTransformer,
    apply_rope,
    make_config,
    rope_tables,
)

torch.set_num_threads(1)


def randomise(model: FlowTransformer, std: float = 0.3, seed: int = 0) -> FlowTransformer:
    """Overwrite every parameter (zero-initialised ones included) so that no path is trivially zero."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model.eval()


def inputs(cfg, B=2, T=10, L=6, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, T, cfg.d_feature, generator=g, dtype=dtype)
    tau = torch.rand(B, generator=g, dtype=dtype)
    text = torch.randn(B, L, cfg.d_text, generator=g, dtype=dtype)
    text_mask = torch.ones(B, L, dtype=torch.bool)
    text_mask[0, 4:] = False  # row 0 has 4 tokens
    skel = torch.randn(B, cfg.d_skel, generator=g, dtype=dtype)
    return x, tau, text, text_mask, skel


def f64_tol(ref):
    """Comparisons of different batch/mask layouts run in float64 (float32 reduction order differs by
    CPU and gave 4e-4 on some): 1e6 eps of the largest magnitude, still ~1e-10 relative."""
    return dict(atol=1e6 * torch.finfo(torch.float64).eps * max(1.0, float(ref.detach().abs().max())), rtol=0)


@pytest.mark.parametrize("adaln", ADALN_MODES)
def test_shapes_and_zero_init_head(adaln):
    cfg = make_config("tiny", adaln=adaln)
    model = FlowTransformer(cfg).eval()
    x, tau, text, tm, skel = inputs(cfg)
    out = model(x, tau, text, tm, skel)
    assert out.shape == x.shape
    assert torch.count_nonzero(out) == 0, "zero-initialised output head must give x1_hat = 0 at init"
    # One optimiser step moves the head off zero (AdaLN-Zero + zero head do not block learning).
    model.train()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    loss = (model(x, tau, text, tm, skel) - x).pow(2).mean()
    loss.backward()
    opt.step()
    model.eval()
    assert torch.count_nonzero(model(x, tau, text, tm, skel)) > 0


def test_padded_frames_do_not_influence_valid_frames():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg)).double()
    x, tau, text, tm, skel = inputs(cfg, T=12, dtype=torch.float64)
    fm = torch.ones(2, 12, dtype=torch.bool)
    fm[0, 8:] = False
    fm[1, 10:] = False
    a = model(x, tau, text, tm, skel, fm)
    x2 = x.clone()
    x2[~fm] = torch.randn(int((~fm).sum()), cfg.d_feature, dtype=torch.float64) * 10
    b = model(x2, tau, text, tm, skel, fm)
    torch.testing.assert_close(a[fm], b[fm], **f64_tol(a))
    # ...while the same change without the mask does change valid frames (the test can fail).
    assert not torch.allclose(model(x, tau, text, tm, skel)[fm], model(x2, tau, text, tm, skel)[fm], atol=1e-3)


def test_text_padding_content_and_length_do_not_matter():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg)).double()
    x, tau, text, tm, skel = inputs(cfg, dtype=torch.float64)
    a = model(x, tau, text, tm, skel)
    text2 = text.clone()
    text2[~tm] = 100 * torch.randn(int((~tm).sum()), cfg.d_text, dtype=torch.float64)  # garbage at padded positions
    pad = torch.randn(2, 5, cfg.d_text, dtype=torch.float64)  # and 5 more padded columns
    b = model(x, tau, torch.cat([text2, pad], 1), torch.cat([tm, torch.zeros(2, 5, dtype=torch.bool)], 1), skel)
    torch.testing.assert_close(a, b, **f64_tol(a))
    # The real tokens do matter.
    text3 = text.clone()
    text3[0, 0] += 1.0
    assert not torch.allclose(a[0], model(x, tau, text3, tm, skel)[0], atol=1e-4)


def test_null_text_is_finite_and_independent_of_padding():
    cfg = make_config("tiny")
    model = randomise(FlowTransformer(cfg)).double()
    x, tau, text, tm, skel = inputs(cfg, dtype=torch.float64)
    null = torch.zeros_like(tm)
    a = model(x, tau, text, null, skel)
    assert torch.isfinite(a).all()
    b = model(x, tau, torch.randn(2, 1, cfg.d_text, dtype=torch.float64), torch.zeros(2, 1, dtype=torch.bool), skel)
    torch.testing.assert_close(a, b, **f64_tol(a))
    assert not torch.allclose(a, model(x, tau, text, tm, skel), atol=1e-3)


def test_joint_attention_flag_removes_joint_self_attention():
    on, off = make_config("tiny"), make_config("tiny", joint_attention=False)
    m_on, m_off = FlowTransformer(on), FlowTransformer(off)
    names_on = {n for n, _ in m_on.named_parameters()}
    names_off = {n for n, _ in m_off.named_parameters()}
    assert any(".joint_attn." in n for n in names_on)
    assert not any(".joint_attn." in n for n in names_off)
    assert names_off < names_on
    # What goes: joint qkv/proj and their [d] modulation (3 x shift/scale/gate of width d) per block.
    d = on.d_joint
    per_block = (d * 3 * d + 3 * d) + (d * d + d) + (on.d_hidden * 3 * d + 3 * d)
    assert m_on.num_params() - m_off.num_params() == on.n_layers * per_block
    x, tau, text, tm, skel = inputs(off)
    assert randomise(m_off)(x, tau, text, tm, skel).shape == x.shape


def test_joint_attention_mixes_joints_within_a_frame():
    """With joint self-attention, a change in one joint token reaches the other joints of the same
    frame inside the block (the only other inter-joint path is the frame-level mixing)."""
    cfg = make_config("tiny", n_layers=1)
    model = randomise(FlowTransformer(cfg))
    block = model.blocks[0]
    B, T, J, d = 1, 3, cfg.n_joints, cfg.d_joint
    h = torch.randn(B, T, J, d)
    rope = (model.rope_j_cos, model.rope_j_sin)
    x = block.norm_jsa(h).reshape(B * T, J, d)
    y = block.joint_attn(x, *rope)
    x2 = x.clone()
    x2[0, 5] += 1.0  # joint 5 of frame 0
    y2 = block.joint_attn(x2, *rope)
    assert (y2[0] - y[0]).abs().amax(-1).gt(1e-4).sum() > 1  # other joints of frame 0 changed
    torch.testing.assert_close(y2[1:], y[1:])  # other frames untouched (attention is per frame)


def test_rope_scores_depend_on_relative_position_only():
    cos, sin = rope_tables(40, 8, 10000.0)
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(8, generator=g), torch.randn(8, generator=g)
    rq = apply_rope(q.expand(40, 8), cos, sin)
    rk = apply_rope(k.expand(40, 8), cos, sin)
    s = rq @ rk.T  # [40, 40] scores q@m . k@n
    torch.testing.assert_close(torch.diagonal(s, 3)[:10], torch.full((10,), float(s[0, 3])), atol=1e-5, rtol=0)
    assert abs(float(s[0, 3] - s[0, 4])) > 1e-4


def test_attention_implementations_agree():
    cfg = make_config("tiny")
    ref = randomise(FlowTransformer(cfg)).double()
    x, tau, text, tm, skel = inputs(cfg, T=12, dtype=torch.float64)
    fm = torch.ones(2, 12, dtype=torch.bool)
    fm[1, 9:] = False
    a = ref(x, tau, text, tm, skel, fm)
    for j, f in [("matmul", "matmul"), ("sdpa", "matmul"), ("matmul", "sdpa")]:
        other = FlowTransformer(dataclasses.replace(cfg, joint_attn_impl=j, frame_attn_impl=f)).double().eval()
        other.load_state_dict(ref.state_dict())
        torch.testing.assert_close(other(x, tau, text, tm, skel, fm)[fm], a[fm], **f64_tol(a))


def test_state_dict_holds_no_derived_buffers_and_round_trips():
    cfg = make_config("tiny")
    a = randomise(FlowTransformer(cfg))
    sd = a.state_dict()
    assert not any("rope" in k for k in sd)
    b = FlowTransformer(cfg).eval()
    b.load_state_dict(sd, strict=True)
    args = inputs(cfg)
    torch.testing.assert_close(a(*args), b(*args))
    assert dataclasses.asdict(cfg) == type(cfg).from_dict(cfg.to_dict()).to_dict()


def test_too_long_sequence_and_bad_config_raise():
    cfg = make_config("tiny")
    model = FlowTransformer(cfg)
    x, tau, text, tm, skel = inputs(cfg, T=cfg.max_frames + 1)
    with pytest.raises(ValueError, match="max_frames"):
        model(x, tau, text, tm, skel)
    with pytest.raises(ValueError, match="divisible"):
        make_config("default", d_hidden=260)
    with pytest.raises(KeyError):
        make_config("huge")


def test_presets_are_consistent_with_the_feature_layout():
    for name, cfg in PRESETS.items():
        J = cfg.n_joints
        assert cfg.d_feature == 8 + 24 * J and cfg.d_skel == 12 * J, name
    assert PRESETS["default"].n_joints == 22 and PRESETS["tiny"].n_joints == 22
    c = make_config("paper", n_joints=22, d_hidden=440, n_heads=10, n_joint_heads=2)
    assert (c.d_feature, c.d_skel) == (536, 264)


def test_paper_config_parameter_count_and_forward(capsys):
    """Paper: 12 layers, 12 heads, D_h = 432, J = 24 -> ~58M parameters; removing joint attention
    costs only ~0.4M. Printed for the record (pytest -s shows it)."""
    counts = {}
    with torch.device("meta"):  # count without allocating or initialising
        for adaln in ADALN_MODES:
            cfg = make_config("paper", adaln=adaln)
            n = FlowTransformer(cfg).num_params()
            n_off = FlowTransformer(dataclasses.replace(cfg, joint_attention=False)).num_params()
            counts[adaln] = (n, n - n_off)
        t5 = FlowTransformer(make_config("paper", d_text=1024)).num_params()
    with capsys.disabled():
        print("\npaper config (12 x 432, J = 24) parameters; paper reports ~58M, joint attention ~0.4M")
        for k, (n, dj) in counts.items():
            print(f"  adaln={k:13s} {n / 1e6:6.2f}M  (joint self-attention: {dj / 1e6:.2f}M)")
        print(f"  adaln=joint_shared with T5-Large text width 1024: {t5 / 1e6:.2f}M")
    n, dj = counts["joint_shared"]  # the preset's mode: closest to both of the paper's numbers
    assert 55e6 < n < 64e6 and 0.2e6 < dj < 0.6e6
    assert counts["full"][0] > 70e6  # full-width AdaLN everywhere overshoots (~45% AdaLN)
    assert PRESETS["paper"].adaln == "joint_shared"
    cfg = PRESETS["paper"]
    model = FlowTransformer(cfg).eval()
    with torch.no_grad():
        x, tau, text, tm, skel = inputs(cfg, B=1, T=16, L=8)
        out = model(x, tau, text, tm, skel)
    assert out.shape == (1, 16, 584) and torch.isfinite(out).all()
