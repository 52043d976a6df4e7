"""Pages show the truth: the floor is y = 0 in every render (a floating motion floats, and is flagged
on its cell, in the index and in run.json with its offset), and the cells of a comparison row
share one camera distance and height, so a smaller character covers fewer pixels (checked on the
rendered posters), unless the comparison asks for `camera: per-clip`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowcore.motion.grounding import FLOOR_ABOVE_CM, FLOOR_BELOW_CM, floor_check
from flowcore.batch.execution import Executor, TaskRequest
from flowcore.batch.layout import Layout
from flowcore.batch.rendering import render_task
from flowcore.batch.runner import Runner

WALK = "${data_root}/bandai2/data/dataset-2_walk_normal_001.bvh.gz"


def _lift(req: TaskRequest):
    """Test double of an edit: the source raised by 30 cm (a floating result)."""
    from flowcore.motion.motion import Motion

    src = req.source
    return Motion(src.skeleton, src.local_rot, src.root_pos + np.array([0.0, 30.0, 0.0]), src.fps, {"test_double": True})


def _shrink(req: TaskRequest):
    """Test double of a retarget: the source on a skeleton scaled to 0.6 (a child)."""
    from flowcore.motion.motion import Motion

    src = req.source
    return Motion(src.skeleton.scaled(0.6), src.local_rot, src.root_pos * 0.6, src.fps, {"test_double": True})


def _sink(req: TaskRequest):
    """Test double of an edit + retarget: the source lowered by 12 cm (sunk into the floor)."""
    from flowcore.motion.motion import Motion

    src = req.source
    return Motion(src.skeleton, src.local_rot, src.root_pos - np.array([0.0, 12.0, 0.0]), src.fps, {"test_double": True})


JOB = f"""
name: tp
defaults:
  render: {{width: 128, height: 128, fps: 10, filmstrip: 0, shadows: false, poster_frame: middle,
            colors: {{reference: "#3878d9", ours: "#3878d9"}}}}  # one blue: the figure masks below
tasks:
  - {{id: walk, kind: import, source: "{WALK}", prompt: a person walks, seconds: 1}}
  - {{id: small, kind: retarget, source: walk, target_skeleton: child, label: small one}}
  - {{id: lifted, kind: edit, source: walk, prompt: a person walks, tau_min: 0.2, label: lifted one}}
  - {{id: sunk, kind: edit_retarget, source: walk, prompt: a person walks, target_skeleton: tall, label: sunk one}}
comparisons:
  - id: shared
    rows:
      - [walk, small, lifted]
  - id: own
    camera: per-clip
    rows:
      - [walk, small, lifted]
  - id: sunk
    rows:
      - [walk, sunk]
"""


@pytest.fixture(scope="module")
def run_out(tmp_path_factory, data_root, gl):
    from flowcore.batch.jobs import load_job

    tmp = tmp_path_factory.mktemp("truth")
    (tmp / "tp.yaml").write_text(JOB)
    job = load_job(tmp / "tp.yaml", data_root=data_root)
    ex = Executor(model={"edit": _lift, "retarget": _shrink, "edit_retarget": _sink}, checkpoint_id=lambda m: "test",
                  render=render_task)
    res = Runner(job, tmp / "out", ex, progress=False).run()
    assert res.ok, {k: (r.status, r.error) for k, r in res.records.items()}
    return Layout(tmp / "out" / "tp")


def _figure_mask(img: np.ndarray) -> np.ndarray:
    """Pixels of the (blue) stick figure: the floor and background are grey, the label box dark."""
    c = img[..., :3].astype(int)
    m = (c[..., 2] - c[..., 0] > 45) & (c[..., 2] > 110)
    h, w = m.shape
    m[int(0.78 * h):, :int(0.2 * w)] = False  # the label's colour swatch (bottom left)
    return m


def _posters(lay: Layout, page: str, n: int = 3) -> list[np.ndarray]:
    from PIL import Image

    html = lay.compare_page(page).read_text()
    srcs = [s.split('"', 1)[0] for s in html.split(' poster="')[1:]]
    assert len(srcs) == n, srcs
    return [np.asarray(Image.open(lay.compare_page(page).parent / s).convert("RGB")) for s in srcs]


def test_floor_check_thresholds():
    from devkit import synthetic as syn

    d = syn.walk(n_frames=30)
    feet = d["contact_joints"]
    ok = floor_check(d["positions"], d["contacts"], feet)
    assert ok["status"] == "ok" and FLOOR_BELOW_CM < ok["offset_cm"] < FLOOR_ABOVE_CM
    up = floor_check(d["positions"] + [0, 30, 0], d["contacts"], feet)
    assert up["status"] == "above" and up["offset_cm"] == pytest.approx(ok["offset_cm"] + 30, abs=0.01)
    assert "above the floor" in up["warning"] and f"{up['offset_cm']:.1f} cm" in up["warning"]
    down = floor_check(d["positions"] - [0, 12, 0], d["contacts"], feet)
    assert down["status"] == "below" and "under the floor" in down["warning"]
    nocontact = floor_check(d["positions"] + [0, 30, 0], np.zeros_like(d["contacts"]), feet)
    assert nocontact["on"] == "all frames" and nocontact["status"] == "above"


def test_floating_motion_is_flagged_on_its_cell_in_the_index_and_in_run_json(run_out):
    lay = run_out
    man = json.loads(lay.run_json.read_text())
    fl = {t: man["tasks"][t]["floor"] for t in ("walk", "small", "lifted", "sunk")}
    assert fl["walk"]["status"] == "ok" and fl["small"]["status"] == "ok"
    assert fl["sunk"]["status"] == "below" and fl["sunk"]["offset_cm"] == pytest.approx(
        fl["walk"]["offset_cm"] - 12.0, abs=1.0)
    assert fl["lifted"]["status"] == "above"
    assert fl["lifted"]["offset_cm"] == pytest.approx(fl["walk"]["offset_cm"] + 30.0, abs=1.0)
    page = lay.compare_page("shared").read_text()
    assert page.count('class="warning"') == 1 and "above the floor" in page
    cell = page.split("lifted one", 1)[1].split("</figure>", 1)[0]
    assert 'class="warning"' in cell and f"{fl['lifted']['offset_cm']:.1f} cm" in cell
    assert lay.index.read_text().count('class="warning"') == 2
    assert "under the floor" in lay.compare_page("sunk").read_text()


def test_shared_camera_shows_the_smaller_character_smaller_and_the_floor_at_zero(run_out):
    walk, small, lifted = _posters(run_out, "shared")
    m = [_figure_mask(x) for x in (walk, small, lifted)]
    n = [int(x.sum()) for x in m]
    assert n[0] > 150, n
    assert n[1] < 0.6 * n[0], n          # 0.6 scale: ~0.36 of the area, plus joints
    assert 0.75 * n[0] < n[2] < 1.33 * n[0], n  # same size, only raised
    rows = [np.nonzero(x.any(axis=1))[0] for x in m]
    # One camera height: the feet of the walk and of the small one stand on the same image row
    # (the floor, y = 0); the small one's head is far lower; the lifted one is drawn 30 cm higher
    # (its head well above the walk's: the floor was not moved down to its feet).
    assert abs(int(rows[0].max()) - int(rows[1].max())) <= 4, (rows[0].max(), rows[1].max())
    assert int(rows[1].min()) > int(rows[0].min()) + 15, (rows[1].min(), rows[0].min())
    assert int(rows[2].min()) < int(rows[0].min()) - 6, (rows[2].min(), rows[0].min())
    # shared-camera renders live beside the page; the task's own video is still linked
    html = run_out.compare_page("shared").read_text()
    assert 'src="shared/r0-c1-' in html and "../tasks/small/video.mp4" in html


def test_per_clip_camera_frames_each_clip_on_its_own(run_out):
    walk, small, _ = _posters(run_out, "own")
    n = [int(_figure_mask(x).sum()) for x in (walk, small)]
    assert n[1] > 0.7 * n[0], n  # framed to its own size: about as big as the adult
    html = run_out.compare_page("own").read_text()
    assert 'src="../tasks/small/video.mp4"' in html


def test_sunk_motion_is_drawn_under_the_floor_not_on_a_lowered_floor(run_out):
    walk, sunk = _posters(run_out, "sunk", 2)
    rows = [np.nonzero(_figure_mask(x).any(axis=1))[0] for x in (walk, sunk)]
    # The old renderer lowered the floor to the lowest joint, so both stood "on the floor".
    assert int(rows[1].max()) >= int(rows[0].max()) + 3, (rows[1].max(), rows[0].max())
    # Same root path, same shared camera: the floor (checker tiles at y = 0) is the same image in
    # both cells; a floor moved down 12 cm under the sunk one would shift its tiles.
    a, b = walk.astype(int), sunk.astype(int)
    h = a.shape[0]
    keep = ~(_figure_mask(walk) | _figure_mask(sunk))
    for img in (a, b):
        keep &= ~((img[..., 0] > 180) & (img[..., 2] < 140))  # contact markers
    from scipy.ndimage import binary_erosion

    keep = binary_erosion(keep, iterations=3)
    keep[: int(0.45 * h)] = False  # caption, frame counter and the far floor
    keep[int(0.78 * h):] = False   # label
    assert keep.sum() > 1500
    assert np.abs(a - b).max(axis=-1)[keep].mean() < 2.0
