"""Batched model tasks in the job runner (`flowreel run --batch N`; off by default on a CPU, see
flowcore.base.defaults.BATCH_TASKS) (flowcore.batch.runner.Runner._prefetch, api.generate_batch): tasks
that share a checkpoint, a length and the sampler settings run as one sampler call, each task still
gets the motion its own run makes, and a batch that fails falls back to one task at a time.

Real model (the shipped default), real runner; no rendering (render: {video: false}) to keep it short. The
executor's functions are the real ones, wrapped only to count calls."""

from __future__ import annotations

import numpy as np
import pytest

from flowcore.model import api
from flowcore.batch.jobs import load_job
from flowcore.motion.motion import Motion
from flowcore.batch.execution import Executor, api_executor
from flowcore.batch.runner import Runner

PROMPTS = ["a person walks forward", "a person jumps", "a person walks backward"]


def _job(tmp_path, extra: str = ""):
    tasks = "\n".join(f"  - {{id: g{i}, kind: generate, prompt: {p}, seed: {10 + i}, frames: 40}}"
                      for i, p in enumerate(PROMPTS))
    text = f"""
name: batch
defaults: {{steps: 3, solver: euler, render: {{video: false}}}}
tasks:
{tasks}
{extra}
"""
    (tmp_path / "b.yaml").write_text(text)
    return load_job(tmp_path / "b.yaml")


def _counting(ex: Executor, calls: dict[str, list[int]], fail_batch: bool = False) -> Executor:
    single, many = ex.model["generate"], ex.batch["generate"]

    def one(req):
        calls["single"].append(1)
        return single(req)

    def batch(reqs):
        calls["batch"].append(len(reqs))
        if fail_batch:
            raise RuntimeError("a batch that fails")
        return many(reqs)

    return Executor(model={**ex.model, "generate": one}, checkpoint_id=ex.checkpoint_id, render=ex.render,
                    batch={"generate": batch}, batch_key=ex.batch_key)


@pytest.fixture(scope="module")
def engine():
    return api.Engine.load()


def test_compatible_tasks_share_one_sampler_run_and_match_single_runs(tmp_path, engine):
    calls = {"single": [], "batch": []}
    extra = "  - {id: other, kind: generate, prompt: a person runs, seed: 3, frames: 40, steps: 4}"
    res = Runner(_job(tmp_path, extra), tmp_path / "out", _counting(api_executor(), calls), progress=False,
                 batch_tasks=8).run()
    assert all(r.status == "done" for r in res.records.values()), {k: r.error for k, r in res.records.items()}
    assert calls["batch"] == [3]  # g0..g2 together; `other` (4 steps) cannot join them
    assert calls["single"] == [1]
    for i, p in enumerate(PROMPTS):
        alone = api.generate(engine, p, frames=40, steps=3, solver="euler", seed=10 + i)[0]
        got = Motion.load(res.out_dir / "tasks" / f"g{i}" / "motion.npz")
        assert np.abs(got.positions() - alone.positions()).max() < 1e-3  # cm
    shares = [res.records[f"g{i}"].model_s for i in range(3)]
    assert max(shares) - min(shares) < 0.5 * max(shares)  # the batch's time, shared


def test_a_failed_batch_falls_back_to_one_task_at_a_time(tmp_path):
    calls = {"single": [], "batch": []}
    res = Runner(_job(tmp_path), tmp_path / "out", _counting(api_executor(), calls, fail_batch=True),
                 progress=False, batch_tasks=8).run()
    assert calls["batch"] == [3] and len(calls["single"]) == 3
    assert all(r.status == "done" for r in res.records.values())


def test_cached_tasks_are_not_batched_again(tmp_path):
    job = _job(tmp_path)
    Runner(job, tmp_path / "out", api_executor(), progress=False, batch_tasks=8).run()
    calls = {"single": [], "batch": []}
    res = Runner(_job(tmp_path), tmp_path / "out", _counting(api_executor(), calls), progress=False,
                 batch_tasks=8).run()
    assert calls == {"single": [], "batch": []}
    assert all(r.status == "cached" for r in res.records.values())
