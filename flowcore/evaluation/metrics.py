"""Evaluation metrics of the paper (Table gen, Table retargeting) on plain numpy arrays.

Generation metrics follow the HumanML3D / SnapMoGen evaluator conventions (Guo et al. 2022):
embeddings come from a text-motion retrieval evaluator trained on our data (see flowcore/evaluation/evaluator.py);
R-precision ranks the matching text among a batch of 32 by Euclidean distance; FID is the Fréchet
distance of motion-embedding Gaussians; diversity is the mean distance of random pairs; multimodality the
mean distance between generations of the same prompt; CLIP-score the mean text-motion cosine.
Repeated draws give the mean and a 95% confidence interval (mean ± 1.96 σ/√n), as the paper reports.

Retargeting metrics follow SAN's convention: global joint-position MSE averaged over (T, J, xyz) and
divided by the squared character height, reported ×10^3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy import linalg


# ----------------------------------------------------------------------------- statistics
@dataclass(frozen=True)
class Estimate:
    """Mean and 95% confidence half-width over repeated draws."""

    mean: float
    ci95: float
    n: int

    def __str__(self) -> str:
        return f"{self.mean:.3f}±{self.ci95:.3f}"

    def to_dict(self) -> dict:
        return {"mean": self.mean, "ci95": self.ci95, "n": self.n}


def _mean_ci(values: np.ndarray) -> Estimate:
    """Mean ± 1.96 σ/√n of float64 draws (the CI rule of every repeated metric)."""
    ci = 1.96 * values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else 0.0
    return Estimate(float(values.mean()), float(ci), len(values))


def repeated(fn: Callable[[np.random.Generator], float], repeats: int = 20, seed: int = 0) -> Estimate:
    """Run `fn(rng)` `repeats` times with independent generators; mean ± 1.96 σ/√n."""
    rngs = np.random.default_rng(seed).spawn(repeats)
    return _mean_ci(np.array([fn(r) for r in rngs], dtype=np.float64))


def estimate(values: Sequence[float]) -> Estimate:
    """`repeated`'s mean ± 1.96 σ/√n of draws made elsewhere; non-finite draws are left out (NaN, n = 0
    when none is left)."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return Estimate(float("nan"), float("nan"), 0)
    return _mean_ci(v)


# ----------------------------------------------------------------------------- generation
def _pairwise_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances [N, M] between rows of a [N, d] and b [M, d]."""
    d2 = (a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None, :]
    return np.sqrt(np.maximum(d2, 0.0))


def r_precision(text_emb: np.ndarray, motion_emb: np.ndarray, top_k: int = 3, batch: int = 32,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """Top-1..top_k retrieval accuracy of the matching text for each motion, in shuffled batches of
    `batch` pairs (HumanML3D protocol). Rows i of text_emb and motion_emb [N, d] are pairs.
    Returns [top_k] fractions."""
    n = len(text_emb)
    order = (rng or np.random.default_rng(0)).permutation(n)
    hits = np.zeros(top_k)
    count = 0
    for start in range(0, n - batch + 1, batch):
        idx = order[start:start + batch]
        dist = _pairwise_dist(motion_emb[idx], text_emb[idx])  # [B, B]
        rank = (dist < np.diag(dist)[:, None]).sum(1)           # 0 = the true text is nearest
        for k in range(top_k):
            hits[k] += (rank <= k).sum()
        count += len(idx)
    if count == 0:
        raise ValueError(f"r_precision needs at least {batch} pairs, got {n}")
    return hits / count


def fid(real: np.ndarray, gen: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to real [N, d] and generated [M, d] embeddings."""
    mu1, mu2 = real.mean(0), gen.mean(0)
    s1, s2 = np.cov(real, rowvar=False), np.cov(gen, rowvar=False)
    covmean = linalg.sqrtm(s1 @ s2)
    if not np.isfinite(covmean).all():
        eps = np.eye(len(s1)) * 1e-6
        covmean = linalg.sqrtm((s1 + eps) @ (s2 + eps))
    covmean = np.real(covmean)
    return float(((mu1 - mu2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * np.trace(covmean))


def diversity(emb: np.ndarray, n_pairs: int = 300, rng: np.random.Generator | None = None) -> float:
    """Mean Euclidean distance of `n_pairs` random pairs of embeddings [N, d]."""
    rng = rng or np.random.default_rng(0)
    n_pairs = min(n_pairs, len(emb))
    a = rng.choice(len(emb), n_pairs, replace=False)
    b = rng.choice(len(emb), n_pairs, replace=False)
    return float(np.linalg.norm(emb[a] - emb[b], axis=1).mean())


def multimodality(emb_per_text: np.ndarray, n_pairs: int = 10, rng: np.random.Generator | None = None) -> float:
    """Mean distance between pairs of generations of the same text: emb_per_text [N, R, d], R >= 2."""
    rng = rng or np.random.default_rng(0)
    n, r, _ = emb_per_text.shape
    a = rng.integers(0, r, size=(n, n_pairs))
    b = (a + rng.integers(1, r, size=(n, n_pairs))) % r  # a != b
    rows = np.arange(n)[:, None]
    return float(np.linalg.norm(emb_per_text[rows, a] - emb_per_text[rows, b], axis=-1).mean())


def clip_score(text_emb: np.ndarray, motion_emb: np.ndarray) -> float:
    """Mean cosine similarity of paired text and motion embeddings [N, d]."""
    t = text_emb / np.linalg.norm(text_emb, axis=1, keepdims=True).clip(1e-12)
    m = motion_emb / np.linalg.norm(motion_emb, axis=1, keepdims=True).clip(1e-12)
    return float((t * m).sum(1).mean())


# ----------------------------------------------------------------------------- retargeting
def mse_height_normalised(pred: np.ndarray, gt: np.ndarray, height: float) -> float:
    """SAN convention: mean over (T, J, xyz) of squared global-position error / height². Multiply by
    10^3 for the paper's tables. pred, gt [T, J, 3] in cm; height in cm."""
    if pred.shape != gt.shape:
        raise ValueError(f"shape mismatch: pred {pred.shape} vs gt {gt.shape}")
    return float(((pred - gt) ** 2).mean() / (height ** 2))


def contact_accuracy(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(per-label accuracy, frame accuracy) of contact labels [T, 4] (L heel, L toe, R heel, R toe);
    frame accuracy requires all four labels right in a frame."""
    pred, gt = np.asarray(pred, bool), np.asarray(gt, bool)
    eq = pred == gt
    return float(eq.mean()), float(eq.all(axis=1).mean())


def bone_length_error(positions: np.ndarray, parents: Sequence[int], target_lengths: np.ndarray) -> float:
    """Mean relative bone-length error |l_t - l*| / l* over frames and non-root bones: how well a
    retargeted motion [T, J, 3] conforms to the target skeleton's bone lengths [J]."""
    par = np.asarray(parents)
    child = np.nonzero(par >= 0)[0]
    child = child[target_lengths[child] > 1e-6]
    lengths = np.linalg.norm(positions[:, child] - positions[:, par[child]], axis=-1)  # [T, B]
    return float((np.abs(lengths - target_lengths[child]) / target_lengths[child]).mean())
