"""Multi-process training: two CPU processes (torchrun, gloo) keep bitwise-identical weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from flowcore.model import checkpoint as ckpt

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(data_root, tmp_path_factory) -> Path:
    from flowcore.training.data import build_cache

    out = tmp_path_factory.mktemp("ddp") / "cache"
    build_cache(data_root, out, limit=4, characters=["Aj", "Kaya"], workers=1, progress=False)
    return out


def test_two_process_ddp_ranks_stay_identical(cache, tmp_path):
    out, dump = tmp_path / "run", tmp_path / "dump"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "flowcore.cli.train", "--config", str(REPO / "configs" / "tiny.yaml"), "--debug-dump", str(dump),
           "--", f"data={cache}", f"out={out}", "steps=6", "batch_size=8", "log_every=2", "checkpoint_every=3"]
    res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    r0, r1 = (json.loads((dump / f"rank{r}.json").read_text()) for r in (0, 1))
    assert (r0["world"], r0["step"], r1["step"]) == (2, 6, 6)
    assert r0["sha256"] == r1["sha256"] and r0["ema_sha256"] == r1["ema_sha256"]
    w0, w1 = (ckpt.read_tensors(dump / f"rank{r}.safetensors") for r in (0, 1))
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    # rank 0 alone wrote the checkpoint and the log; its raw weights are the ranks' weights
    state = ckpt.read_tensors(out / "checkpoint" / ckpt.STATE_TENSORS)
    assert all(torch.equal(state[f"model.{k}"], w0[k]) for k in w0)
    assert {"rng.0.noise", "rng.1.noise"} <= set(state)  # both ranks' RNG streams, for exact resume
    assert not torch.equal(state["rng.0.noise"], state["rng.1.noise"])  # ranks draw different noise
    meta = ckpt.read_json(out / "checkpoint" / ckpt.STATE_JSON)
    assert meta["world_size"] == 2 and meta["step"] == 6
    logs = [json.loads(s) for s in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [2, 4, 6]
    # the checkpoint loads for inference like any other
    model, side = ckpt.load_model(out)
    assert side.step == 6 and side.train_config["batch_size"] == 8


def _torchrun(cache: Path, cwd: Path, out: Path, dump: Path, *extra: str, resume: bool = False) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "flowcore.cli.train", "--config", str(REPO / "configs" / "tiny.yaml"), "--debug-dump", str(dump),
           *(["--resume"] if resume else []), "--", f"data={cache}", f"out={out}", "batch_size=8",
           "schedule=constant", *extra]
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]


@pytest.mark.slow
def test_ddp_resume_is_exact(cache, tmp_path):
    """2 processes: 6 steps straight == 3 steps + --resume to 6 (every rank restores its own RNG)."""
    _torchrun(cache, tmp_path, tmp_path / "a", tmp_path / "da", "steps=6")
    _torchrun(cache, tmp_path, tmp_path / "b", tmp_path / "db", "steps=3")
    _torchrun(cache, tmp_path, tmp_path / "b", tmp_path / "db", "steps=6", resume=True)
    digests = {json.loads((tmp_path / d / f"rank{r}.json").read_text())["sha256"] for d in ("da", "db") for r in (0, 1)}
    assert len(digests) == 1
