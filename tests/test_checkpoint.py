"""Checkpoint format: atomic directory swap, exact optimizer round trip, load_model without unpickling."""

from __future__ import annotations

import dataclasses
import json
import pickle

import pytest
import torch

from flowcore.model import checkpoint as ckpt
from flowcore.base.errors import InputError
from flowcore.model.transformer import PRESETS, FlowTransformer

torch.set_num_threads(1)


def _tiny_model(seed: int = 0) -> FlowTransformer:
    torch.manual_seed(seed)
    m = FlowTransformer(PRESETS["tiny"])
    with torch.no_grad():  # the head is zero-initialised; perturb so outputs depend on every weight
        for p in m.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return m


def _sidecar(model: FlowTransformer) -> ckpt.Sidecar:
    cfg = model.cfg
    D_gen = 8 + 12 * cfg.n_joints
    return ckpt.Sidecar(model_config=dataclasses.asdict(cfg),
                        feature_layout={"J": cfg.n_joints, "D_gen": D_gen, "D": cfg.d_feature,
                                        "gen": [0, D_gen], "ret": [D_gen, cfg.d_feature]},
                        normalization={"mean": [0.0] * cfg.d_feature, "std": [1.0] * cfg.d_feature},
                        text_encoder={"id": "test", "dim": cfg.d_text, "max_tokens": 8}, step=7)


def _inputs(cfg, B: int = 2, T: int = 10, L: int = 5):
    g = torch.Generator().manual_seed(3)
    return (torch.randn(B, T, cfg.d_feature, generator=g), torch.rand(B, generator=g),
            torch.randn(B, L, cfg.d_text, generator=g), torch.ones(B, L, dtype=torch.bool),
            torch.randn(B, cfg.d_skel, generator=g), torch.ones(B, T, dtype=torch.bool))


def _write(tmp_path, model):
    files = {ckpt.MODEL_WEIGHTS: ckpt.tensors_to_bytes(model.state_dict()),
             ckpt.MODEL_SIDECAR: _sidecar(model).to_json().encode()}
    return ckpt.write_checkpoint_dir(tmp_path / "checkpoint", files)


def test_load_model_round_trip_never_unpickles(tmp_path, monkeypatch):
    model = _tiny_model().eval()
    d = _write(tmp_path, model)

    def forbidden(*a, **k):
        raise AssertionError("checkpoint loading must not unpickle")

    monkeypatch.setattr(torch, "load", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    for path in (d, d / ckpt.MODEL_WEIGHTS, d / ckpt.MODEL_SIDECAR, tmp_path):  # dir, files, training out dir
        loaded, side = ckpt.load_model(path)
        assert side.step == 7 and side.model_config == dataclasses.asdict(model.cfg)
        assert not loaded.training
        x = _inputs(model.cfg)
        with torch.no_grad():
            assert torch.equal(loaded(*x), model(*x))


def test_atomic_swap_keeps_old_checkpoint_on_failure(tmp_path):
    d = _write(tmp_path, _tiny_model(0))
    before = (d / ckpt.MODEL_WEIGHTS).read_bytes()

    with pytest.raises(TypeError):  # a value that is not bytes fails mid-write
        ckpt.write_checkpoint_dir(d, {ckpt.MODEL_WEIGHTS: b"new", ckpt.MODEL_SIDECAR: object()})
    assert (d / ckpt.MODEL_WEIGHTS).read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]  # no temp dirs left behind
    # a crash between the two renames leaves only .checkpoint.old: it is still found
    d.rename(tmp_path / ".checkpoint.old")
    assert ckpt.resolve_checkpoint_dir(tmp_path) == tmp_path / ".checkpoint.old"
    ckpt.load_model(tmp_path)


def test_load_model_rejects_mismatch_and_bad_sidecar(tmp_path):
    model = _tiny_model()
    d = _write(tmp_path, model)
    side = json.loads((d / ckpt.MODEL_SIDECAR).read_text())
    side["model_config"]["n_layers"] = 3
    (d / ckpt.MODEL_SIDECAR).write_text(json.dumps(side))
    with pytest.raises(InputError, match="model.safetensors.*missing"):
        ckpt.load_model(d)
    side["model_config"]["n_layers"] = model.cfg.n_layers
    side["surprise"] = 1
    (d / ckpt.MODEL_SIDECAR).write_text(json.dumps(side))
    with pytest.raises(InputError, match=r"model\.json.*unknown sidecar keys \['surprise'\]"):
        ckpt.load_model(d)
    (d / ckpt.MODEL_WEIGHTS).write_bytes(b"\x00" * 16)
    del side["surprise"]
    (d / ckpt.MODEL_SIDECAR).write_text(json.dumps(side))
    with pytest.raises(InputError, match="cannot read safetensors"):
        ckpt.load_model(d)
    with pytest.raises(InputError, match="no checkpoint found"):
        ckpt.load_model(tmp_path / "nowhere")


def test_optimizer_state_round_trip_is_exact():
    def step(model, opt, seed):
        x = _inputs(model.cfg)
        torch.manual_seed(seed)
        loss = model(*x).square().mean() + sum(p.square().sum() for p in model.parameters()) * 1e-3
        opt.zero_grad()
        loss.backward()
        opt.step()

    a = _tiny_model()
    opt_a = torch.optim.AdamW(a.parameters(), lr=1e-3, betas=(0.9, 0.95), weight_decay=0.1)
    for s in range(3):
        step(a, opt_a, s)
    tensors, meta = ckpt.optimizer_to_flat(opt_a)
    json.dumps(meta)  # the non-tensor part is JSON-able
    blob = ckpt.tensors_to_bytes(tensors)
    from safetensors.torch import load

    b = _tiny_model(1)
    b.load_state_dict(a.state_dict())
    opt_b = torch.optim.AdamW(b.parameters(), lr=5.0)  # hyper-parameters come from the checkpoint
    ckpt.optimizer_from_flat(opt_b, load(blob), json.loads(json.dumps(meta)))
    assert opt_b.param_groups[0]["lr"] == 1e-3 and opt_b.param_groups[0]["betas"] == (0.9, 0.95)
    step(a, opt_a, 9)
    step(b, opt_b, 9)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)


def test_code_version_names_package():
    v = ckpt.code_version()
    from flowcore import __version__

    assert v["package"] == __version__ and "git" in v
