"""A job must not change the user's frames (issue 22): motion files of import, copy and flow
retarget, and edit tasks keep the source's frame rate and frame count for 24, 30, 60 and 120 fps
sources (the model runs at its own 30 fps in between); an explicit other rate covers the whole clip.

Sources are short synthetic clips on flowreel22 whose duration is not a whole number of model
frames (1 s + 1 source frame), the case where a resample to 30 fps and nothing back dropped the last
frame (313 -> 157, 132 -> 66 in the issue). The shipped model runs with 2 solver steps: the test is
about frames, not quality. No video (`render: {video: false}`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flowcore.batch.jobs import load_job
from flowcore.batch.layout import Layout
from flowcore.batch.runner import Runner, default_executor
from flowcore.motion.motion import Motion, save_motion
from flowcore.motion.topology import default_skeleton

FPS = (24, 30, 60, 120)


def clip(fps: int) -> Motion:
    """1 s + one frame of a swinging walk-like motion at `fps`: T = fps + 2 frames (not a multiple of 30 fps)."""
    sk = default_skeleton()
    T = fps + 2
    t = np.arange(T) / fps
    rot = np.broadcast_to(np.eye(3), (T, sk.num_joints, 3, 3)).copy()
    for j, name in enumerate(sk.joint_names):
        if "hip" in name or "shoulder" in name:
            sign = 1.0 if name.startswith("left") else -1.0
            rot[:, j] = Rotation.from_euler("x", sign * 0.4 * np.sin(2 * np.pi * t)).as_matrix()
    root = np.stack([np.zeros(T), np.full(T, sk.hip_height()), 100.0 * t], axis=1)  # cm, walking +Z
    return Motion(sk, rot, root, float(fps), {"source": f"synthetic-{fps}"})


@pytest.fixture(scope="module")
def job_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fps")
    tasks = []
    for fps in FPS:
        save_motion(clip(fps), tmp / f"c{fps}.npz")
        tasks += [
            f"  - {{id: src{fps}, kind: import, source: c{fps}.npz, prompt: a person walks}}",
            f"  - {{id: copy{fps}, kind: retarget, source: src{fps}, target_skeleton: tall, method: copy}}",
            f"  - {{id: flow{fps}, kind: retarget, source: src{fps}, target_skeleton: tall, steps: 2}}",
            f"  - {{id: file{fps}, kind: retarget, source: c{fps}.npz, target_skeleton: short, steps: 2}}",
            f"  - {{id: edit{fps}, kind: edit, source: src{fps}, prompt: a person runs, steps: 2}}",
        ]
    text = "name: fps\ndefaults:\n  render: {video: false}\ntasks:\n" + "\n".join(tasks) + "\n"
    (tmp / "fps.yaml").write_text(text)
    job = load_job(tmp / "fps.yaml")
    res = Runner(job, tmp / "out", default_executor(), progress=False, pages=False).run()
    assert res.ok, {k: r.error for k, r in res.records.items() if r.error}
    return Layout(job.output_dir(tmp / "out"))


@pytest.mark.parametrize("fps", FPS)
@pytest.mark.parametrize("kind", ["src", "copy", "flow", "file", "edit"])
def test_job_motion_files_keep_the_source_frames(job_run, fps, kind):
    src = clip(fps)
    tid = f"{kind}{fps}"
    m = Motion.load(job_run.motion_npz(tid))
    assert (m.n_frames, m.fps) == (src.n_frames, float(fps)), tid
    from flowcore.motion.bvh import read_bvh

    b = read_bvh(job_run.task_dir(tid) / "motion.bvh")
    assert b.root_positions().shape[0] == src.n_frames
    task = json.loads((job_run.task_dir(tid) / "task.json").read_text())
    assert task["frames"] == src.n_frames and task["fps"] == fps


@pytest.mark.parametrize("fps", FPS)
def test_copy_retarget_follows_the_source_to_its_last_frame(job_run, fps):
    """The output's root path spans the source's (scaled): the last source frame is not dropped."""
    src = clip(fps)
    m = Motion.load(job_run.motion_npz(f"copy{fps}"))
    ratio = m.skeleton.hip_height() / src.skeleton.hip_height()
    travel = m.root_pos[-1, 2] - m.root_pos[0, 2]
    assert travel == pytest.approx((src.root_pos[-1, 2] - src.root_pos[0, 2]) * ratio, rel=1e-6)


@pytest.mark.parametrize("src_fps,fps", [(60, 30), (24, 30), (120, 50), (30, 24)])
def test_an_explicit_rate_covers_the_whole_clip(src_fps, fps):
    src = clip(src_fps)
    out = src.resampled(fps, cover_end=True)
    t_end = (src.n_frames - 1) / src_fps
    assert out.n_frames == int(np.ceil(t_end * fps - 1e-9)) + 1
    np.testing.assert_allclose(out.root_pos[0], src.root_pos[0])
    np.testing.assert_allclose(out.root_pos[-1], src.root_pos[-1])  # both ends included
    np.testing.assert_allclose(out.local_rot[-1], src.local_rot[-1], atol=1e-12)
    # inside, frame k is at k / fps: the root moves at 100 cm/s
    np.testing.assert_allclose(out.root_pos[:-1, 2], 100.0 * np.arange(out.n_frames - 1) / fps, atol=1e-9)
