"""The text- and skeleton-conditioned rectified-flow transformer (paper Sec. "Model Architecture").

Read top-down: embedders -> attention helpers -> block -> final layer -> model -> presets.

Shapes: B batch, T frames, J joints, d = D_h / J per-joint width, D_h hidden width, D feature width
(8 + 24 J), L text tokens, d_text text-encoder width, d_skel = 12 J skeleton-condition width.

One block (the paper's order), with AdaLN-Zero modulation from c = phi(MLP(sin(tau)) + MLP_skel(S)):

    joint tokens  H [B, T, J, d]
      H += g1 * JointSelfAttn(AdaLN(H))        over the J joints of each frame, joint RoPE
      H += g2 * JointTextAttn(AdaLN(H), E_jnt) joint tokens query the text (projected to d)
    frame tokens  F = concat_j H [B, T, D_h]
      F += g3 * FrameSelfAttn(AdaLN(F))        over the T frames, frame RoPE, frame padding mask
      F += g4 * FrameTextAttn(AdaLN(F), E_frm) frame tokens query the text (projected to D_h)
      F += g5 * SwiGLU(AdaLN(F))               expansion ffn_mult = 3
    H = reshape(F) [B, T, J, d]

The network predicts the clean target x1_hat (flowcore/model/flow.py turns it into a velocity).

Null conditions (classifier-free guidance): null text is an all-padding text row (text_mask all
False); its cross-attention output is exactly zero, so no NaN can come from a softmax over no keys.
Null skeleton is the zero (normalised) vector.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """AdaLN affine: x * (1 + scale) + shift (shift/scale already broadcastable to x)."""
    return x * (1 + scale) + shift


#################################################################################
#                                  Config                                       #
#################################################################################

ADALN_MODES = ("full", "joint_shared", "single")
ATTN_IMPLS = ("sdpa", "matmul")


@dataclass
class ModelConfig:
    """Sizes and switches of FlowTransformer. JSON-able (stored in the checkpoint sidecar).

    adaln:
      "full"          every sub-layer gets its own shift/scale/gate over its full width: joint
                      sub-layers get a separate [d] modulation per joint (3 * D_h outputs each),
                      frame sub-layers 3 * D_h each -> 15 * D_h outputs per block (~45 % of params).
      "joint_shared"  joint sub-layers get one [d] modulation shared by all joints (3 * d each);
                      frame sub-layers as "full". Matches the paper's 58M / "~0.4M for joint
                      attention" best (see tests/test_model.py::test_paper_config_parameter_count).
      "single"        PixArt-alpha adaLN-single: one modulation MLP shared by all blocks plus a
                      learned per-block offset table; modulation widths as "full".
    joint_attention: False removes joint self-attention (the paper's ablation); joint-level text
      cross-attention stays.
    joint_attn_impl / frame_attn_impl: "matmul" (explicit softmax(QK^T)V) or "sdpa"
      (F.scaled_dot_product_attention). Same maths; picked by measured speed on CPU.
    """

    n_layers: int = 12
    n_heads: int = 12  # frame attention heads: head dim D_h / n_heads (even, for RoPE)
    d_hidden: int = 432  # D_h
    n_joints: int = 24  # J; D_h % J == 0
    d_feature: int = 8 + 24 * 24  # D = D_gen + D_ret = 8 + 12J + 12J
    d_text: int = 384  # text encoder width (MiniLM-L6: 384, T5-Large: 1024)
    d_skel: int = 12 * 24  # skeleton condition S [12J]
    dropout: float = 0.1
    joint_attention: bool = True
    max_frames: int = 320  # longest sequence one forward accepts (the training window)
    ffn_mult: int = 3
    n_joint_heads: int = 3  # joint attention heads: head dim d / n_joint_heads (even, for RoPE)
    adaln: str = "joint_shared"
    joint_attn_impl: str = "sdpa"
    frame_attn_impl: str = "sdpa"
    rope_base: float = 10000.0
    time_freq_dim: int = 256

    def __post_init__(self) -> None:
        D, J = self.d_hidden, self.n_joints
        if min(J, self.n_heads, self.n_joint_heads) < 1:
            raise ValueError("n_joints, n_heads and n_joint_heads must be >= 1")
        checks = [
            (D % J == 0, f"d_hidden ({D}) must be divisible by n_joints ({J})"),
            (D % self.n_heads == 0 and (D // self.n_heads) % 2 == 0,
             f"d_hidden ({D}) / n_heads ({self.n_heads}) must be an even integer (RoPE)"),
            ((D // J) % self.n_joint_heads == 0 and (D // J // self.n_joint_heads) % 2 == 0,
             (f"d = d_hidden / n_joints ({D // J if D % J == 0 else D / J}) / n_joint_heads "
              f"({self.n_joint_heads}) must be an even integer (RoPE)")),
            (self.adaln in ADALN_MODES, f"adaln must be one of {ADALN_MODES}, got {self.adaln!r}"),
            (self.joint_attn_impl in ATTN_IMPLS and self.frame_attn_impl in ATTN_IMPLS,
             f"attention impls must be in {ATTN_IMPLS}"),
            (self.n_layers >= 1 and self.max_frames >= 1 and self.ffn_mult >= 1, "sizes must be >= 1"),
            (0.0 <= self.dropout < 1.0, f"dropout must be in [0, 1), got {self.dropout}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    @property
    def d_joint(self) -> int:
        """d = D_h / J, the width of one joint token."""
        return self.d_hidden // self.n_joints

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**d)


def feature_dims(n_joints: int) -> tuple[int, int]:
    """(D, d_skel) of the paper's feature layout for J joints: D = 8 + 24 J, d_skel = 12 J."""
    return 8 + 24 * n_joints, 12 * n_joints


#################################################################################
#               Embedding layers for flow time, skeleton and text              #
#################################################################################


class TimestepEmbedder(nn.Module):
    """Flow time tau in [0, 1] -> c_tau [B, D_h]: sinusoidal features of 1000 tau, then an MLP."""

    def __init__(self, d_hidden: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_hidden))

    @staticmethod
    def sinusoidal(tau: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
        """[B] -> [B, dim]. tau is scaled by 1000 so that the frequencies span the unit interval."""
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=tau.device) / half)
        args = 1000.0 * tau.float()[:, None] * freqs[None]
        emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
        if dim % 2:
            emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
        return emb

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        # The embedding is computed in float32; cast to the weights' dtype so a model in double runs.
        return self.mlp(self.sinusoidal(tau, self.freq_dim).to(self.mlp[0].weight.dtype))


class SkeletonEmbedder(nn.Module):
    """Skeleton condition S [B, 12J] (normalised; zero = null skeleton) -> c_s [B, D_h]."""

    def __init__(self, d_skel: int, d_hidden: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_skel, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_hidden))

    def forward(self, skel: torch.Tensor) -> torch.Tensor:
        return self.mlp(skel)


class TextProjector(nn.Module):
    """Text states e [B, L, d_text] -> E_jnt [B, L, d] and E_frm [B, L, D_h] (two separate linears).

    Padded positions are zeroed so that their content never matters (they are also masked)."""

    def __init__(self, d_text: int, d_joint: int, d_hidden: int):
        super().__init__()
        self.to_joint = nn.Linear(d_text, d_joint)
        self.to_frame = nn.Linear(d_text, d_hidden)

    def forward(self, text: torch.Tensor, text_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        keep = text_mask[..., None].to(text.dtype)  # [B, L, 1]
        text = text * keep  # [B, L, d_text]
        return self.to_joint(text) * keep, self.to_frame(text) * keep  # [B, L, d], [B, L, D_h]


#################################################################################
#                     Rotary embeddings and attention helpers                   #
#################################################################################


def rope_tables(n: int, head_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin [n, head_dim / 2] for positions 0..n-1 (half-split convention, as GPT-NeoX/LLaMA)."""
    inv = 1.0 / base ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim)  # [hd/2]
    ang = torch.arange(n, dtype=torch.float64)[:, None] * inv[None]  # [n, hd/2]
    return ang.cos().float(), ang.sin().float()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate the channel pairs (i, i + hd/2) of x [..., hd] by position angles; cos/sin broadcast
    to [..., hd/2] (callers shape them so that the position axis lines up)."""
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)


def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor | None,
              dropout: float, impl: str) -> torch.Tensor:
    """softmax(q k^T / sqrt(hd)) v. q [N, h, Q, hd], k/v [N, h, K, hd], key_mask [N, K] bool
    (True = attend) or None. Rows of key_mask must not be all False (callers guard that)."""
    if impl == "sdpa":
        mask = None if key_mask is None else key_mask[:, None, None, :]  # [N, 1, 1, K]
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
    att = (q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)  # [N, h, Q, K]
    if key_mask is not None:
        att = att.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    att = att.softmax(dim=-1)
    if dropout > 0:
        att = F.dropout(att, p=dropout)
    return att @ v  # [N, h, Q, hd]


class SelfAttention(nn.Module):
    """Multi-head self-attention with rotary position embeddings over the token axis."""

    def __init__(self, dim: int, n_heads: int, dropout: float, impl: str):
        super().__init__()
        self.n_heads, self.dropout, self.impl = n_heads, dropout, impl
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                key_mask: torch.Tensor | None = None) -> torch.Tensor:
        N, n, C = x.shape  # [N, n, C]; cos/sin [n, hd/2]
        qkv = self.qkv(x).view(N, n, 3, self.n_heads, C // self.n_heads)  # [N, n, 3, h, hd]
        qk = apply_rope(qkv[:, :, :2], cos[:, None, None], sin[:, None, None])  # [N, n, 2, h, hd] q and k at once
        q, k = qk.transpose(1, 3).unbind(2)  # 2 x [N, h, n, hd]
        v = qkv[:, :, 2].transpose(1, 2)  # [N, h, n, hd]
        p = self.dropout if self.training else 0.0
        out = attention(q, k, v, key_mask, p, self.impl)  # [N, h, n, hd]
        return self.proj(out.transpose(1, 2).reshape(N, n, C))  # [N, n, C]


class CrossAttention(nn.Module):
    """Multi-head cross-attention from motion tokens to text tokens (no positions: the text
    encoder's states carry them). Queries of a batch row with no valid text get exactly zero."""

    def __init__(self, dim: int, n_heads: int, dropout: float, impl: str):
        super().__init__()
        self.n_heads, self.dropout, self.impl = n_heads, dropout, impl
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
        B, n, C = x.shape  # [B, n, C] queries (n = T or T * J)
        L, h = text.shape[1], self.n_heads
        q = self.q(x).view(B, n, h, C // h).transpose(1, 2)  # [B, h, n, hd]
        k, v = self.kv(text).view(B, L, 2, h, C // h).permute(2, 0, 3, 1, 4).unbind(0)  # 2 x [B, h, L, hd]
        has_text = text_mask.any(dim=1)  # [B]
        safe_mask = text_mask | ~has_text[:, None]  # [B, L]: all-padding rows attend anywhere...
        p = self.dropout if self.training else 0.0
        out = attention(q, k, v, safe_mask, p, self.impl)  # [B, h, n, hd]
        out = out * has_text[:, None, None, None].to(out.dtype)  # ...and are zeroed: null text -> 0
        return self.proj(out.transpose(1, 2).reshape(B, n, C))  # [B, n, C]


class SwiGLU(nn.Module):
    """FFN(x) = W3 (silu(W1 x) * W2 x), hidden width ffn_mult * dim."""

    def __init__(self, dim: int, mult: int, dropout: float):
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * mult * dim)
        self.w3 = nn.Linear(mult * dim, dim)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = self.w12(x).chunk(2, dim=-1)  # 2 x [..., mult * dim]
        return self.w3(self.dropout(F.silu(a) * b))  # [..., dim]


#################################################################################
#                                 Core block                                    #
#################################################################################


JOINT_SUBLAYERS = ("joint_self", "joint_text")            # on joint tokens [B, T, J, d]
FRAME_SUBLAYERS = ("frame_self", "frame_text", "ffn")     # on frame tokens [B, T, D_h]


class Modulation(NamedTuple):
    """AdaLN-Zero parameters of one sub-layer: x -> x + gate * f(norm(x) * (1 + scale) + shift)."""

    shift: torch.Tensor
    scale: torch.Tensor
    gate: torch.Tensor


def sublayers(cfg: ModelConfig) -> tuple[str, ...]:
    """A block's modulated sub-layers, in the order of its modulation vector."""
    joint = JOINT_SUBLAYERS if cfg.joint_attention else JOINT_SUBLAYERS[1:]
    return joint + FRAME_SUBLAYERS


def modulation_widths(cfg: ModelConfig) -> list[int]:
    """Output widths of one block's modulation, in order: (shift, scale, gate) per sub-layer of
    `sublayers(cfg)`: [joint self-attn (if enabled), joint text-attn, frame self-attn, frame text-attn, FFN]."""
    D, d = cfg.d_hidden, cfg.d_joint
    jw = d if cfg.adaln == "joint_shared" else D  # joint sub-layer width: shared [d] or per-joint [J*d]
    return [jw if name in JOINT_SUBLAYERS else D for name in sublayers(cfg) for _ in range(3)]


class FlowBlock(nn.Module):
    """One transformer block with AdaLN-Zero (shift/scale/gate per sub-layer)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        D, d, J = cfg.d_hidden, cfg.d_joint, cfg.n_joints
        self.J, self.d, self.cfg = J, d, cfg
        self.widths = modulation_widths(cfg)
        if cfg.adaln == "single":
            self.mod_table = nn.Parameter(torch.zeros(sum(self.widths)))  # added to the shared modulation
        else:
            self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(D, sum(self.widths)))
        if cfg.joint_attention:
            self.norm_jsa = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
            self.joint_attn = SelfAttention(d, cfg.n_joint_heads, cfg.dropout, cfg.joint_attn_impl)
        self.norm_jca = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.joint_text_attn = CrossAttention(d, cfg.n_joint_heads, cfg.dropout, cfg.joint_attn_impl)
        self.norm_fsa = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.frame_attn = SelfAttention(D, cfg.n_heads, cfg.dropout, cfg.frame_attn_impl)
        self.norm_fca = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.frame_text_attn = CrossAttention(D, cfg.n_heads, cfg.dropout, cfg.frame_attn_impl)
        self.norm_ffn = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.ffn = SwiGLU(D, cfg.ffn_mult, cfg.dropout)
        self.drop = nn.Dropout(cfg.dropout)

    def modulations(self, c: torch.Tensor, shared: torch.Tensor | None) -> dict[str, Modulation]:
        """c [B, D_h] -> {sub-layer: Modulation}, each tensor [B, 1, J or 1, d] (joint sub-layers) or
        [B, 1, D_h] (frame sub-layers)."""
        mod = shared + self.mod_table if self.cfg.adaln == "single" else self.adaLN_modulation(c)  # [B, sum(w)]
        parts = mod.split(self.widths, dim=-1)
        B = c.shape[0]
        out = {}
        for k, name in enumerate(sublayers(self.cfg)):
            shape = (B, 1, -1, self.d) if name in JOINT_SUBLAYERS else (B, 1, -1)
            out[name] = Modulation(*(p.view(*shape) for p in parts[3 * k:3 * k + 3]))
        return out

    def forward(self, h: torch.Tensor, c: torch.Tensor, shared: torch.Tensor | None,
                e_jnt: torch.Tensor, e_frm: torch.Tensor, text_mask: torch.Tensor,
                frame_mask: torch.Tensor | None, rope_j: tuple[torch.Tensor, torch.Tensor],
                rope_f: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        B, T, J, d = h.shape  # [B, T, J, d] joint tokens
        m = self.modulations(c, shared)  # {sub-layer: (shift, scale, gate)}
        if self.cfg.joint_attention:
            js = m["joint_self"]
            x = modulate(self.norm_jsa(h), js.shift, js.scale).reshape(B * T, J, d)  # [B*T, J, d] one sequence per frame
            h = h + js.gate * self.drop(self.joint_attn(x, *rope_j)).view(B, T, J, d)  # [B, T, J, d]
        jt = m["joint_text"]
        x = modulate(self.norm_jca(h), jt.shift, jt.scale).reshape(B, T * J, d)  # [B, T*J, d]
        h = h + jt.gate * self.drop(self.joint_text_attn(x, e_jnt, text_mask)).view(B, T, J, d)  # [B, T, J, d]
        f = h.reshape(B, T, J * d)  # [B, T, D_h] frame tokens = concatenated joints
        fs, ft, ff = m["frame_self"], m["frame_text"], m["ffn"]
        f = f + fs.gate * self.drop(self.frame_attn(modulate(self.norm_fsa(f), fs.shift, fs.scale), *rope_f,
                                                    frame_mask))  # [B, T, D_h]
        f = f + ft.gate * self.drop(self.frame_text_attn(modulate(self.norm_fca(f), ft.shift, ft.scale), e_frm,
                                                         text_mask))  # [B, T, D_h]
        f = f + ff.gate * self.drop(self.ffn(modulate(self.norm_ffn(f), ff.shift, ff.scale)))  # [B, T, D_h]
        return f.view(B, T, J, d)  # [B, T, J, d]


class FinalLayer(nn.Module):
    """Norm(H) per joint token, reshape to D_h, zero-initialised Linear to the feature width."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.d_joint, eps=1e-6)
        self.linear = nn.Linear(cfg.d_hidden, cfg.d_feature)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        B, T, J, d = h.shape  # [B, T, J, d]
        return self.linear(self.norm(h).reshape(B, T, J * d))  # [B, T, D]


#################################################################################
#                                 The model                                     #
#################################################################################


class FlowTransformer(nn.Module):
    """x1_hat = f(x_tau, tau; text, skeleton): the paper's dual-conditioned DiT over joint tokens."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        D, d = cfg.d_hidden, cfg.d_joint
        self.x_embedder = nn.Linear(cfg.d_feature, D)  # W_in, b_in
        self.t_embedder = TimestepEmbedder(D, cfg.time_freq_dim)
        self.s_embedder = SkeletonEmbedder(cfg.d_skel, D)
        self.cond_merge = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))  # phi
        self.text_proj = TextProjector(cfg.d_text, d, D)
        if cfg.adaln == "single":
            self.shared_modulation = nn.Sequential(nn.SiLU(), nn.Linear(D, sum(modulation_widths(cfg))))
        self.blocks = nn.ModuleList([FlowBlock(cfg) for _ in range(cfg.n_layers)])
        self.final_layer = FinalLayer(cfg)
        # RoPE tables: derived, never saved (persistent=False keeps them out of the state dict).
        self.register_buffer("rope_j_cos", torch.empty(0), persistent=False)
        self.register_buffer("rope_j_sin", torch.empty(0), persistent=False)
        self.register_buffer("rope_f_cos", torch.empty(0), persistent=False)
        self.register_buffer("rope_f_sin", torch.empty(0), persistent=False)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """All initialisation in one place (DiT recipe)."""
        cfg = self.cfg

        def _basic_init(module: nn.Module) -> None:
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

        self.apply(_basic_init)
        # Timestep MLP: small normal init (DiT). The skeleton MLP and phi keep Xavier: stacking three
        # std-0.02 MLPs would shrink c to ~1e-2 and starve the zero-initialised modulations of gradient.
        nn.init.normal_(self.t_embedder.mlp[0].weight, std=0.02)
        nn.init.normal_(self.t_embedder.mlp[2].weight, std=0.02)
        # AdaLN-Zero: every modulation starts at zero -> gates 0, each block starts as the identity.
        if cfg.adaln == "single":
            nn.init.zeros_(self.shared_modulation[-1].weight)
            nn.init.zeros_(self.shared_modulation[-1].bias)
        for block in self.blocks:
            if cfg.adaln == "single":
                nn.init.zeros_(block.mod_table)
            else:
                nn.init.zeros_(block.adaLN_modulation[-1].weight)
                nn.init.zeros_(block.adaLN_modulation[-1].bias)
        # Zero-initialised output head (paper Eq. output_head): x1_hat = 0 at initialisation.
        nn.init.zeros_(self.final_layer.linear.weight)
        nn.init.zeros_(self.final_layer.linear.bias)
        # Rotary tables.
        jc, js = rope_tables(cfg.n_joints, cfg.d_joint // cfg.n_joint_heads, cfg.rope_base)
        fc, fs = rope_tables(cfg.max_frames, cfg.d_hidden // cfg.n_heads, cfg.rope_base)
        self.rope_j_cos, self.rope_j_sin, self.rope_f_cos, self.rope_f_sin = jc, js, fc, fs

    def num_params(self, trainable_only: bool = True) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

    def forward(self, x: torch.Tensor, tau: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor,
                skel: torch.Tensor, frame_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x [B, T, D] (x_tau, normalised features), tau [B] in [0, 1], text [B, L, d_text],
        text_mask [B, L] bool (True = token), skel [B, d_skel], frame_mask [B, T] bool (True = valid
        frame) or None -> x1_hat [B, T, D]. Outputs at padded frames are unspecified."""
        cfg = self.cfg
        B, T, _ = x.shape
        if T > cfg.max_frames:
            raise ValueError(f"sequence of {T} frames exceeds the model window max_frames={cfg.max_frames}")
        if frame_mask is not None:
            frame_mask = frame_mask | ~frame_mask.any(dim=1, keepdim=True)  # [B, T]; an all-padding row stays finite
        rope_j = (self.rope_j_cos, self.rope_j_sin)  # [J, hd_j]
        rope_f = (self.rope_f_cos[:T], self.rope_f_sin[:T])  # [T, hd_f]
        h = self.x_embedder(x).view(B, T, cfg.n_joints, cfg.d_joint)  # [B, T, J, d]
        c = self.cond_merge(self.t_embedder(tau) + self.s_embedder(skel))  # [B, D_h]
        shared = self.shared_modulation(c) if cfg.adaln == "single" else None  # [B, sum(w)] or None
        e_jnt, e_frm = self.text_proj(text, text_mask)  # [B, L, d], [B, L, D_h]
        for block in self.blocks:
            h = block(h, c, shared, e_jnt, e_frm, text_mask, frame_mask, rope_j, rope_f)  # [B, T, J, d]
        return self.final_layer(h)  # [B, T, D]


#################################################################################
#                                   Presets                                     #
#################################################################################


def make_config(preset: str = "default", n_joints: int | None = None, **overrides: Any) -> ModelConfig:
    """A preset, optionally for another joint count (recomputes d_feature and d_skel) and with any
    field overridden. d_hidden must stay divisible by n_joints."""
    if preset not in PRESETS:
        raise KeyError(f"unknown model preset {preset!r}; known: {sorted(PRESETS)}")
    base = PRESETS[preset]
    fields: dict[str, Any] = {}
    if n_joints is not None:
        D, S = feature_dims(n_joints)
        fields.update(n_joints=n_joints, d_feature=D, d_skel=S)
    fields.update(overrides)
    return dataclasses.replace(base, **fields)


_J22 = feature_dims(22)

PRESETS: dict[str, ModelConfig] = {
    # The paper's configuration (Implementation details): 12 layers, 12 heads, D_h = 432, J = 24
    # (d = 18), FFN x3, dropout 0.1, 320-frame windows; text width 384 (MiniLM, our offline encoder;
    # the paper's T5-Large has 1024).
    "paper": ModelConfig(n_layers=12, n_heads=12, d_hidden=432, n_joints=24, d_feature=feature_dims(24)[0],
                         d_text=384, d_skel=feature_dims(24)[1], dropout=0.1, max_frames=320, n_joint_heads=3),
    # The paper's configuration on our 22-joint topology: D_h = 440 (d = 20), same depth/heads.
    "paper22": ModelConfig(n_layers=12, n_heads=10, d_hidden=440, n_joints=22, d_feature=_J22[0],
                           d_text=384, d_skel=_J22[1], dropout=0.1, max_frames=320, n_joint_heads=2),
    # CPU default on flowreel22 (sized from benchmarks/sampling.py: a 4 s clip, RK4 x 50 steps, in seconds).
    # 4 layers, D_h = 264 (d = 12), 8.2M params: one 3-branch forward of 3 x 120 frames ~38 ms on
    # 2 cores (6 x 176: 42 ms, 6 x 264: 61 ms), i.e. ~8 s for RK4 x 50 steps.
    "default": ModelConfig(n_layers=4, n_heads=6, d_hidden=264, n_joints=22, d_feature=_J22[0],
                           d_text=384, d_skel=_J22[1], dropout=0.1, max_frames=320, n_joint_heads=2),
    # Tests: D_h = 88 (d = 4; a per-joint LayerNorm over d = 2 would keep little but signs).
    "tiny": ModelConfig(n_layers=2, n_heads=2, d_hidden=88, n_joints=22, d_feature=_J22[0],
                        d_text=384, d_skel=_J22[1], dropout=0.0, max_frames=64, n_joint_heads=1),
}
