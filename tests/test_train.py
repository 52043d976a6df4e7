"""Training: config validation, the rectified-flow objective, schedules, data order, exact resume,
graceful stop, and learning on real clips."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from flowcore.training import train as T
from flowcore.base.errors import InputError
from flowcore.model.transformer import PRESETS, FlowTransformer

torch.set_num_threads(1)


# ----------------------------------------------------------------------------------------------
# config


def test_config_rejects_unknown_key_with_file_and_line(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("data: somewhere\nsteps: 10\nlearning_rate: 0.1\n")
    with pytest.raises(InputError) as ei:
        T.load_config(p)
    msg = str(ei.value)
    assert f"{p}:3:" in msg and "unknown key 'learning_rate'" in msg and "lr" in msg


def test_config_type_errors_and_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("data: d\nsteps: 10\nbatch_size: eight\n")
    with pytest.raises(InputError, match=r"c\.yaml:3: key 'batch_size'"):
        T.load_config(p)
    p.write_text("data: d\nsteps: 10\nmodel_overrides: {n_layers: 3}\n")
    cfg = T.load_config(p, ["steps=25", "lr=3e-4", "schedule=constant", "model_overrides.dropout=0.2",
                            "val_split=null"])
    assert (cfg.steps, cfg.lr, cfg.schedule, cfg.val_split) == (25, 3e-4, "constant", None)
    assert cfg.model_overrides == {"n_layers": 3, "dropout": 0.2}
    with pytest.raises(InputError, match="p_both \\+ p_text"):
        T.load_config(p, ["p_both=0.6", "p_text=0.6"])
    with pytest.raises(InputError, match="not KEY=VALUE"):
        T.load_config(p, ["steps"])
    with pytest.raises(InputError, match="unknown key 'stpes'"):
        T.load_config(p, ["stpes=3"])
    with pytest.raises(InputError, match="missing required key 'data'"):
        p.write_text("steps: 3\n")
        T.load_config(p)


def test_shipped_configs_validate():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    names = sorted(root.glob("*.yaml"))
    assert any(n.name == "tiny.yaml" for n in names)
    for n in names:
        cfg = T.load_config(n)
        assert cfg.model in PRESETS, n


def test_model_overrides_unknown_field_is_an_error():
    cfg = T.TrainConfig(data="d", model_overrides={"n_layer": 2})
    with pytest.raises(InputError, match="model_overrides.*n_layer"):
        T.model_config_for(cfg, 22, 8 + 24 * 22, 384)
    cfg = T.TrainConfig(data="d", window=100, model_overrides={"n_layers": 1})
    mc = T.model_config_for(cfg, 22, 8 + 24 * 22, 384)
    assert mc.n_layers == 1 and mc.max_frames == 100 and mc.d_feature == 8 + 24 * 22


# ----------------------------------------------------------------------------------------------
# objective and schedules


def test_rf_loss_is_per_block_and_masked():
    torch.manual_seed(0)
    model = FlowTransformer(PRESETS["tiny"])  # zero-initialised head: x1_hat == 0 exactly
    J = model.cfg.n_joints
    blocks = T.Blocks(8 + 12 * J, 12 * J)
    B, W = 3, 12
    x1 = torch.empty(B, W, blocks.D)
    x1[..., : blocks.D_gen] = 1.0
    x1[..., blocks.D_gen:] = 3.0
    mask = torch.ones(B, W, dtype=torch.bool)
    mask[1, 8:] = False
    mask[2, 3:] = False
    x0 = torch.randn(B, W, blocks.D)
    tau = torch.rand(B)
    text, tmask = torch.zeros(B, 4, 384), torch.zeros(B, 4, dtype=torch.bool)
    skel = torch.randn(B, 12 * J)
    loss, g, r = T.rf_loss(model, x1, mask, text, tmask, skel, x0, tau, blocks, 1.0, 0.5)
    # each block is averaged over its own channels: the 264-channel ret block does not outweigh gen
    assert g.item() == pytest.approx(1.0) and r.item() == pytest.approx(9.0)
    assert loss.item() == pytest.approx(1.0 + 0.5 * 9.0)
    # padded frames do not count, whatever their content
    torch.nn.init.normal_(model.final_layer.linear.weight, std=0.1)
    ref = T.rf_loss(model, x1, mask, text, tmask, skel, x0, tau, blocks)[0]
    x1b, x0b = x1.clone(), x0.clone()
    x1b[~mask] = 1e3
    x0b[~mask] = -1e3
    other = T.rf_loss(model, x1b, mask, text, tmask, skel, x0b, tau, blocks)[0]
    assert torch.allclose(ref, other, rtol=1e-6, atol=0)


def test_condition_dropout_rates():
    n = 200_000
    u = torch.rand(n, generator=torch.Generator().manual_seed(0))
    tidx = torch.randint(1, 50, (n,))
    skel = torch.ones(n, 6)
    t2, s2 = T.condition_dropout(tidx, skel, u, p_both=0.1, p_text=0.1)
    null_text = t2 == 0
    zero_skel = (s2 == 0).all(dim=1)
    assert null_text.float().mean().item() == pytest.approx(0.2, abs=0.005)
    assert zero_skel.float().mean().item() == pytest.approx(0.1, abs=0.005)
    assert bool((null_text | ~zero_skel).all())  # skeleton is never dropped without the text
    assert bool(((t2 == tidx) | null_text).all())


def test_lr_schedule():
    cfg = T.TrainConfig(data="d", steps=1000, warmup=100, lr=1e-3, min_lr_ratio=0.1)
    lrs = [T.lr_at(s, cfg) for s in range(1000)]
    assert lrs[0] == pytest.approx(1e-5) and lrs[99] == pytest.approx(1e-3)
    assert all(a <= b for a, b in zip(lrs[:100], lrs[1:100]))
    assert all(a >= b for a, b in zip(lrs[100:], lrs[101:]))
    assert lrs[550] == pytest.approx(0.55e-3, rel=1e-2) and lrs[-1] == pytest.approx(1e-4, rel=1e-3)
    const = T.TrainConfig(data="d", steps=1000, warmup=10, schedule="constant")
    assert {T.lr_at(s, const) for s in range(10, 1000)} == {const.lr}
    assert T.ema_decay_at(0, cfg) == pytest.approx(0.1) and T.ema_decay_at(10**6, cfg) == cfg.ema_decay


def test_step_sampler_shards_and_resumes():
    n, world = 11, 2
    per = math.ceil(n / world)
    streams = [list(itertools.islice(iter(T.StepSampler(n, 5, r, world)), 3 * per)) for r in range(world)]
    assert [d for _, d in streams[0]] == [0] * per + [1] * per + [2] * per  # draw = epoch
    streams = [[i for i, _ in st] for st in streams]
    for e in range(3):
        epoch = [streams[r][e * per:(e + 1) * per] for r in range(world)]
        assert set(epoch[0]) | set(epoch[1]) == set(range(n))  # each epoch covers every window
    assert streams[0][:per] != streams[0][per:2 * per]  # and is reshuffled
    resumed = [i for i, _ in itertools.islice(iter(T.StepSampler(n, 5, 1, world, start=7)), 10)]
    assert resumed == streams[1][7:17]


def test_weights_digest_detects_one_ulp():
    torch.manual_seed(0)
    m = FlowTransformer(PRESETS["tiny"])
    d0 = T.weights_digest(m)
    with torch.no_grad():
        p = next(m.parameters())
        p.view(-1)[0] = torch.nextafter(p.view(-1)[0], torch.tensor(math.inf))
    assert T.weights_digest(m) != d0


# ----------------------------------------------------------------------------------------------
# real data: a handful of clips from ../shared/data, built with the data pipeline into tmp

import json  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from flowcore.model import checkpoint as ckpt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny.yaml"


@pytest.fixture(scope="module")
def tiny_cache(data_root, tmp_path_factory) -> Path:
    """4 Bandai clips + 4 Mixamo motions on 2 characters (~14 clips), 30 fps."""
    from flowcore.training.data import build_cache

    out = tmp_path_factory.mktemp("cache") / "tiny"
    build_cache(data_root, out, limit=4, characters=["Aj", "Kaya"], workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def one_clip_cache(data_root, tmp_path_factory) -> Path:
    from flowcore.training.data import build_cache

    out = tmp_path_factory.mktemp("cache") / "one"
    build_cache(data_root, out, limit=1, sources=("bandai",), workers=1, progress=False)
    return out


def _cfg(cache: Path, out: Path, *overrides: str) -> T.TrainConfig:
    return T.load_config(TINY, [f"data={cache}", f"out={out}", *overrides])


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def _state(out: Path) -> dict[str, torch.Tensor]:
    return ckpt.read_tensors(out / "checkpoint" / ckpt.STATE_TENSORS)


TIMING = {"steps_per_s", "samples_per_s", "wall_s", "cpu_s"}


def test_resume_is_bitwise_exact(tiny_cache, tmp_path):
    """20 steps straight == 10 steps, stop, resume 10 (with a DataLoader worker on the resumed leg)."""
    a, b = tmp_path / "a", tmp_path / "b"
    ra = T.train(_cfg(tiny_cache, a, "steps=20", "log_every=5", "checkpoint_every=7"), progress=False)
    assert ra.step == 20
    T.train(_cfg(tiny_cache, b, "steps=20", "log_every=5", "checkpoint_every=7"), progress=False, stop_after=10)
    assert ckpt.read_json(b / "checkpoint" / ckpt.STATE_JSON)["step"] == 10
    with pytest.raises(InputError, match="already holds a checkpoint"):
        T.train(_cfg(tiny_cache, b, "steps=20"), progress=False)
    with pytest.raises(InputError, match="config differs.*lr"):
        T.train(_cfg(tiny_cache, b, "steps=20", "lr=0.5"), resume=True, progress=False)
    rb = T.train(_cfg(tiny_cache, b, "steps=20", "log_every=5", "checkpoint_every=7", "num_workers=1"),
                 resume=True, progress=False)
    assert rb.step == 20
    sa, sb = _state(a), _state(b)
    assert sa.keys() == sb.keys() and any(k.startswith("optim.") for k in sa)
    diff = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert diff == []  # raw weights, EMA, AdamW moments and RNG states all bitwise equal
    ea = ckpt.read_tensors(a / "checkpoint" / ckpt.MODEL_WEIGHTS)
    eb = ckpt.read_tensors(b / "checkpoint" / ckpt.MODEL_WEIGHTS)
    assert all(torch.equal(ea[k], eb[k]) for k in ea)
    strip = lambda rs: [{k: v for k, v in r.items() if k not in TIMING} for r in rs]  # noqa: E731
    assert strip(_records(a)) == strip(_records(b))  # the log of the resumed run has no gap or duplicate
    assert [r["step"] for r in _records(b)] == [5, 10, 15, 20]

    # the sidecar carries what inference needs
    model, side = ckpt.load_model(b)
    D = model.cfg.d_feature
    assert side.step == 20 and side.weights == "ema"
    assert len(side.normalization["mean"]) == D and len(side.normalization["skel_std"]) == model.cfg.d_skel
    assert side.topology == "flowreel22" and side.default_skeleton["joint_names"][0] == "Hips"
    assert side.text_encoder["id"] == "minilm-l6-v2" and side.text_encoder["dim"] == model.cfg.d_text
    assert side.feature_layout["gen"] == [0, 8 + 12 * 22] and side.fps == 30.0 and side.window == 60
    assert side.code_version["package"] and side.data["summary"]["clips"] > 0
    assert side.train_config["steps"] == 20 and model.cfg.max_frames == 60


def test_cpu_budget_stops_with_a_checkpoint_and_a_validation_loss(tiny_cache, tmp_path):
    """cpu_budget_s: the loop stops once its CPU time (over resumed stretches) reaches the budget,
    with a checkpoint and the EMA validation loss in the last log record; resuming with a larger
    budget continues from there, counting the first stretch's CPU time."""
    out = tmp_path / "budget"
    common = ["steps=100000", "log_every=1000", "checkpoint_every=100000", "eval_every=100000", "eval_batches=1"]
    r = T.train(_cfg(tiny_cache, out, *common, "cpu_budget_s=1.5"), progress=False)
    assert 0 < r.step < 100000 and r.checkpoint is not None
    last = _records(out)[-1]
    assert last["step"] == r.step and 1.5 <= last["cpu_s"] < 60 and "val_loss" in last
    r2 = T.train(_cfg(tiny_cache, out, *common, "cpu_budget_s=3.0"), resume=True, progress=False)
    recs = _records(out)
    assert r2.step > r.step and recs[-1]["cpu_s"] >= 3.0 and recs[-1]["cpu_s"] > last["cpu_s"]


def test_sigterm_saves_a_checkpoint_and_resume_matches(tiny_cache, tmp_path):
    """SIGTERM: the running step finishes, a checkpoint is written, exit 0; resuming continues exactly."""
    out = tmp_path / "sig"
    common = ["schedule=constant", "log_every=1", "checkpoint_every=100000"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "flowcore.cli.train", "--config", str(TINY), "--",
                             f"data={tiny_cache}", f"out={out}", "steps=100000", *common],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            log = out / "log.jsonl"
            if log.is_file() and len(log.read_text().splitlines()) >= 3:
                break
            if proc.poll() is not None:
                pytest.fail(f"training exited early: {proc.communicate()[1][-2000:]}")
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert "stopped by SIGTERM" in err
    k = ckpt.read_json(out / "checkpoint" / ckpt.STATE_JSON)["step"]
    assert 3 <= k < 100000 and _records(out)[-1]["step"] == k  # saved right after the last finished step
    T.train(_cfg(tiny_cache, out, f"steps={k + 4}", *common), resume=True, progress=False)
    ref = tmp_path / "ref"
    T.train(_cfg(tiny_cache, ref, f"steps={k + 4}", *common), progress=False)
    s1, s2 = _state(out), _state(ref)
    assert all(torch.equal(s1[k_], s2[k_]) for k_ in s1 if k_.startswith(("model.", "ema.", "optim.")))


def test_loss_decreases_on_real_clips(tiny_cache, tmp_path):
    out = tmp_path / "run"
    T.train(_cfg(tiny_cache, out, "steps=100", "log_every=10", "checkpoint_every=1000"), progress=False)
    recs = _records(out)
    first, last = recs[0]["loss"], float(np.mean([r["loss"] for r in recs[-3:]]))
    print(f"tiny config, {recs[-1]['samples_per_s']:.0f} samples/s: loss {first:.3f} (steps 1-10) -> "
          f"{last:.3f} (steps 71-100), gen {recs[0]['loss_gen']:.3f} -> {recs[-1]['loss_gen']:.3f}, "
          f"ret {recs[0]['loss_ret']:.3f} -> {recs[-1]['loss_ret']:.3f}")
    assert last < 0.8 * first
    assert recs[-1]["loss_gen"] < recs[0]["loss_gen"] and recs[-1]["loss_ret"] < recs[0]["loss_ret"]
    assert all(math.isfinite(r["grad_norm"]) and r["lr"] > 0 for r in recs)


class _OneWindow(torch.utils.data.Dataset):
    """One real window of one real clip, served for every index (the overfitting target)."""

    def __init__(self, ds):
        self.window = ds.item(0, 0)

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i):
        return self.window


def test_overfit_one_clip_and_sample_it(one_clip_cache, tmp_path):
    """Train on one real 32-frame window until it is memorised, then generate it with flow.sample."""
    from flowcore.model import flow

    out = tmp_path / "overfit"
    cfg = _cfg(one_clip_cache, out, "window=32", "batch_size=8", "steps=200", "lr=3e-3", "warmup=10",
               "schedule=constant", "p_both=0", "p_text=0", "ema_decay=0.99", "log_every=50",
               "checkpoint_every=1000", "model_overrides.d_hidden=88")
    comp = T.build_components(cfg)
    comp.dataset = _OneWindow(comp.dataset)
    T.train(cfg, components=comp, progress=False)
    model, side = ckpt.load_model(out)
    target = comp.dataset.window
    cond = flow.Condition.from_prompts(comp.text.encoder, [target["prompt"]] * 4, torch.as_tensor(target["skel"]))
    x = flow.sample(model, cond, 32, solver="euler", steps=50, w_text=1.0, w_skel=1.0, seed=0)
    err = (x - target["x"]).square().mean(dim=(1, 2))  # normalised feature units
    base = target["x"].square().mean()  # error of predicting the feature mean
    # root-relative joint positions (x_gen 'ric' block) in cm, after de-normalisation
    ric = slice(*side.feature_layout["gen_ric"])
    std, mean = torch.tensor(side.normalization["std"]), torch.tensor(side.normalization["mean"])
    pos = lambda v: (v * std + mean)[..., ric].reshape(*v.shape[:-1], -1, 3)  # noqa: E731
    cm = (pos(x) - pos(target["x"])).norm(dim=-1).mean(dim=(1, 2))
    print(f"overfit: sample MSE {[round(e, 4) for e in err.tolist()]} vs {base.item():.3f} for the mean; "
          f"joint position error {[round(c, 2) for c in cm.tolist()]} cm")
    assert err.median() < 0.15 * base
    assert cm.median() < 5.0


def test_flowreel_train_command(tiny_cache, tmp_path, capsys):
    from flowcore.cli.main import main

    bad = tmp_path / "bad.yaml"
    bad.write_text(f"data: {tiny_cache}\nsteps: 3\nwindow: 60\nbatchsize: 4\n")
    assert main(["train", "--config", str(bad)]) == 2
    assert f"{bad}:4: unknown key 'batchsize'" in capsys.readouterr().err
    out = tmp_path / "cli"
    assert main(["train", "--config", str(TINY), "--out", str(out), f"data={tiny_cache}", "steps=3",
                 "log_every=1"]) == 0
    err = capsys.readouterr().err
    assert "step 3/3" in err and "samples_s=" in err  # progress bar with per-block losses and throughput
    assert "gen=" in err and "ret=" in err
    assert [r["step"] for r in _records(out)] == [1, 2, 3] and (out / "config.yaml").is_file()
    assert main(["train", "--config", str(TINY), "--out", str(out), f"data={tiny_cache}", "steps=5",
                 "log_every=1", "--resume"]) == 0
    assert [r["step"] for r in _records(out)] == [1, 2, 3, 4, 5]
