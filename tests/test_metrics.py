"""Metric conventions checked against cases with known answers."""

import numpy as np
import pytest

from flowcore.evaluation import metrics


def test_r_precision_perfect_and_chance():
    rng = np.random.default_rng(0)
    text = rng.normal(size=(320, 16))
    perfect = metrics.r_precision(text, text + 1e-3 * rng.normal(size=text.shape))
    assert perfect[0] == pytest.approx(1.0)
    chance = metrics.r_precision(text, rng.normal(size=text.shape), rng=rng)
    # top-k of 32 at random: k/32
    assert chance == pytest.approx([1 / 32, 2 / 32, 3 / 32], abs=0.04)
    assert (np.diff(chance) >= 0).all()


def test_fid_zero_for_same_and_grows_with_shift():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(2000, 8))
    b = rng.normal(size=(2000, 8))
    assert metrics.fid(a, b) < 0.05
    # a mean shift of 2 along every axis adds |Δμ|² = 4 * 8 = 32
    assert metrics.fid(a, b + 2.0) == pytest.approx(32.0, rel=0.05)


def test_diversity_and_multimodality_scale():
    rng = np.random.default_rng(2)
    emb = rng.normal(size=(1000, 32))
    d1 = metrics.diversity(emb, rng=np.random.default_rng(0))
    d2 = metrics.diversity(3 * emb, rng=np.random.default_rng(0))
    assert d2 == pytest.approx(3 * d1)
    same = np.repeat(emb[:50, None], 5, axis=1)
    assert metrics.multimodality(same) == 0.0
    assert metrics.multimodality(rng.normal(size=(50, 5, 32))) > 0


def test_clip_score_bounds():
    rng = np.random.default_rng(3)
    t = rng.normal(size=(100, 8))
    assert metrics.clip_score(t, 2 * t) == pytest.approx(1.0)
    assert metrics.clip_score(t, -t) == pytest.approx(-1.0)


def test_repeated_ci_shrinks_with_more_draws():
    fn = lambda rng: float(rng.normal())  # noqa: E731
    few, many = metrics.repeated(fn, repeats=10), metrics.repeated(fn, repeats=400)
    assert many.ci95 < few.ci95
    assert abs(many.mean) < 3 * many.ci95 + 1e-9


def test_retarget_metrics_conventions():
    gt = np.zeros((10, 22, 3))
    pred = gt.copy()
    pred[..., 0] = 1.7  # 1.7 cm error on x only, character height 170 cm
    # SAN: mean over (T, J, xyz) -> 1.7² / 3 / 170²
    assert metrics.mse_height_normalised(pred, gt, 170.0) == pytest.approx(1.7**2 / 3 / 170**2)
    c_gt = np.array([[1, 1, 0, 0], [1, 0, 0, 0]], bool)
    c_pr = np.array([[1, 1, 0, 0], [1, 1, 0, 0]], bool)
    assert metrics.contact_accuracy(c_pr, c_gt) == (pytest.approx(7 / 8), pytest.approx(0.5))


def test_bone_length_error():
    parents = [-1, 0, 1]
    pos = np.array([[[0, 0, 0], [0, 10, 0], [0, 10, 5]]], float)
    assert metrics.bone_length_error(pos, parents, np.array([0, 10, 5.0])) == 0.0
    assert metrics.bone_length_error(pos, parents, np.array([0, 20, 5.0])) == pytest.approx(0.25)
