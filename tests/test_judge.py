"""The independent judge (flowcore/evaluation/judge.py, issue 12): features on constructed cases built from real
Bandai-2 takes, and classifiers fitted on a small real subset that beat chance on held-out takes.

Needs ../shared/data/bandai2 (or $FLOWREEL_DATA_ROOT); skips with the reason otherwise. ~15 s."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from flowcore.evaluation import judge as J

# as tests/conftest.py: ../shared/data beside the repository, or $FLOWREEL_DATA_ROOT
DATA_ROOT = Path(os.environ.get("FLOWREEL_DATA_ROOT", Path(__file__).resolve().parents[2] / "shared" / "data"))
FPS = 30.0


@pytest.fixture(scope="module")
def specs():
    if not (DATA_ROOT / "bandai2" / "data").is_dir():
        pytest.skip(f"Bandai-2 data not found at {DATA_ROOT / 'bandai2'} (set FLOWREEL_DATA_ROOT or place "
                    "shared/data beside the repo)")
    from flowcore.training.data import find_bandai

    return find_bandai(DATA_ROOT)


def _load(spec) -> J.Clip:
    from flowcore.motion.loading import load_motion

    m = load_motion(spec.path, topology="flowreel22")
    return J.Clip(m.positions(), m.skeleton, m.fps, spec.labels["content"], spec.labels["style"], spec.name)


def _first(specs, content: str, style: str = "normal", split: str = "train", n: int = 1) -> list[J.Clip]:
    sel = [s for s in specs if s.labels["content"] == content and s.labels["style"] == style and s.split == split]
    return [_load(s) for s in sel[:n]]


def _rotate_y(P: np.ndarray, angles: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Rotate frame t of P [T, J, 3] by angles[t] (radians) about the vertical axis through centre
    (right-hand rule about +y: +Z turns towards +X, counter-clockwise seen from above)."""
    c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
    x, z = P[..., 0] - centre[0], P[..., 2] - centre[2]
    out = P.copy()
    out[..., 0] = centre[0] + c * x + s * z
    out[..., 2] = centre[2] - s * x + c * z
    return out


def _static(clip: J.Clip, T: int = 90) -> np.ndarray:
    return np.repeat(clip.positions[:1], T, axis=0)


def test_yaw_ramp_reports_the_turn_with_the_left_positive_sign(specs):
    walk = _first(specs, "walk")[0]
    P = walk.positions[:120]
    base = J.turn_degrees(P, walk.skeleton, FPS)
    ramp = np.radians(np.linspace(0.0, 90.0, len(P)))
    left = _rotate_y(P, ramp, P[0, 0])
    right = _rotate_y(P, -ramp, P[0, 0])
    assert J.turn_degrees(left, walk.skeleton, FPS) - base == pytest.approx(90.0, abs=1.0)
    assert J.turn_degrees(right, walk.skeleton, FPS) - base == pytest.approx(-90.0, abs=1.0)
    # a standing pose turned on the spot: exactly the ramp, and the feature vector agrees
    still = _rotate_y(_static(walk), np.radians(np.linspace(0.0, 90.0, 90)), walk.positions[0, 0])
    assert J.turn_degrees(still, walk.skeleton, FPS) == pytest.approx(90.0, abs=0.5)
    f = J.motion_features(still, walk.skeleton, FPS)
    assert f[J.FEATURE_NAMES.index("turn_deg")] == pytest.approx(90.0, abs=0.5)
    # the data's own labels agree with the sign convention (left = counter-clockwise from above)
    lt = [J.turn_degrees(c.positions, c.skeleton, c.fps) for c in _first(specs, "walk-turn-left", n=5)]
    rt = [J.turn_degrees(c.positions, c.skeleton, c.fps) for c in _first(specs, "walk-turn-right", n=5)]
    assert np.median(lt) > 45 and np.median(rt) < -45


def test_features_ignore_where_the_clip_stands_and_faces(specs):
    clip = _first(specs, "walk-turn-left")[0]
    P = clip.positions
    moved = _rotate_y(P, np.full(len(P), np.radians(130.0)), np.zeros(3)) + np.array([250.0, 0.0, -80.0])
    a = J.motion_features(P, clip.skeleton, FPS)
    b = J.motion_features(moved, clip.skeleton, FPS)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_raised_clip_reports_ten_centimetres_more_lowest_foot_height(specs):
    clip = _first(specs, "raise-up-both-hands")[0]
    P = clip.positions
    up = P + np.array([0.0, 10.0, 0.0])
    a = J.plausibility(P, clip.skeleton, FPS)
    b = J.plausibility(up, clip.skeleton, FPS)
    assert np.median(b.lowest_foot) - np.median(a.lowest_foot) == pytest.approx(10.0, abs=1e-6)
    assert np.median(a.lowest_foot) > 2.0  # real capture: foot-joint centres stand above the floor y = 0
    assert not a.below_floor.any()
    down = J.plausibility(P - np.array([0.0, 10.0, 0.0]), clip.skeleton, FPS)
    assert down.below_floor.mean() > 0.9
    # the classification features measure heights from the clip's own foot level: unchanged
    np.testing.assert_allclose(J.motion_features(P, clip.skeleton, FPS), J.motion_features(up, clip.skeleton, FPS),
                               atol=1e-6)


def test_sliding_foot_reports_skate(specs):
    clip = _first(specs, "raise-up-both-hands")[0]
    still = _static(clip)
    p0 = J.plausibility(still, clip.skeleton, FPS)
    assert p0.skate.size > 0 and p0.skate.max() < 1e-6
    slide = still.copy()
    t = np.arange(len(still)) / FPS
    slide[..., 0] += 30.0 * t[:, None]  # the whole standing body glides sideways at 30 cm/s
    p1 = J.plausibility(slide, clip.skeleton, FPS)
    assert p1.skate.size > 0
    assert np.median(p1.skate) == pytest.approx(30.0, abs=0.5)
    pooled = J.pooled_plausibility([p0, p1])
    assert pooled["skate"]["share_over"] == pytest.approx(0.5, abs=0.05)
    # one foot only: its contact frames skate, the planted foot's do not
    one = still.copy()
    ix = [clip.skeleton.index("left_ankle"), clip.skeleton.index("left_toe")]
    one[:, ix, 2] += 30.0 * t[:, None]
    p2 = J.plausibility(one, clip.skeleton, FPS)
    assert 0.4 < np.mean(p2.skate > 20.0) < 0.6


def test_judge_fitted_on_a_small_real_subset_beats_chance_on_held_out_takes(specs):
    contents, styles = J.bandai_label_order()
    train, test = [], []
    for ct in contents:
        for st in styles:
            tr = [s for s in specs if s.labels["content"] == ct and s.labels["style"] == st and s.split == "train"]
            te = [s for s in specs if s.labels["content"] == ct and s.labels["style"] == st and s.split == "test"]
            train += [_load(s) for s in tr[:3]]
            test += [_load(s) for s in te[:1]]
    Xtr = J.featurise(train)
    judge = J.Judge.fit(Xtr, [c.content for c in train], [c.style for c in train],
                        {"content": contents, "style": styles})
    row = J.score_row(judge, test)
    assert row["n"] == len(test) >= 50
    for m in ("knn", "logistic"):
        assert row["content"][m] > 0.5, row["content"]  # chance 0.10
        assert row["style"][m] > 0.35, row["style"]  # chance 0.14
    assert row["turn"]["walk-turn-left"]["median"] > 45 and row["turn"]["walk-turn-right"]["median"] < -45
    lo = judge.loo(folds=5)
    assert lo["content"]["knn_loo"] > 0.5 and lo["content"]["logistic_cv"] > 0.5
    md = J.judge_markdown({"settings": J.JudgeSettings().resolved(), "features": list(J.FEATURE_NAMES),
                           "classifiers": {"knn_k": J.KNN_K, "logistic_C": J.LOGISTIC_C, "implementation": "numpy"},
                           "classes": judge.classes, "train_takes": len(train), "loo": lo, "rows": {"real": row},
                           "real_standing_level_cm": 4.2})
    assert "| real held-out takes |" in md and "walk-turn-left" in md


def test_cli_help():
    from flowcore.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["eval", "judge", "--help"])
    assert exc.value.code == 0
