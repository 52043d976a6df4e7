"""The text-motion retrieval evaluator: contrastive loss, padding, files, and learning on real clips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flowcore.base.errors import InputError
from flowcore.evaluation.evaluator import (
    CacheView,
    Evaluator,
    EvaluatorConfig,
    RetrievalModel,
    info_nce,
    label_key,
    retrieval_scores,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_cache(data_root, tmp_path_factory) -> Path:
    """8 Bandai clips + 8 Mixamo motions on 2 characters, 30 fps."""
    from flowcore.training.data import build_cache

    out = tmp_path_factory.mktemp("evcache") / "tiny"
    build_cache(data_root, out, limit=8, characters=["Aj", "Kaya"], workers=1, progress=False)
    return out


def test_info_nce_masks_same_label_negatives():
    torch.manual_seed(0)
    logits = torch.randn(4, 4)
    keys = ["a", "a", "b", "c"]
    got = info_nce(logits, keys)
    # by hand: rows 0 and 1 drop each other as negatives, in both directions
    lm = logits.clone()
    lm[0, 1] = lm[1, 0] = float("-inf")
    t = torch.arange(4)
    ref = 0.5 * (torch.nn.functional.cross_entropy(lm, t) + torch.nn.functional.cross_entropy(lm.T, t))
    assert torch.allclose(got, ref)
    assert not torch.allclose(got, info_nce(logits, None))
    assert label_key("bandai", "walk/elderly/03", "walk/elderly/03") == label_key("bandai", "walk/elderly/07", "x")
    assert label_key("mixamo", "Idle (1)", "Idle") == label_key("mixamo", "Idle", "Idle") != \
        label_key("mixamo", "Idle", "Idle", mirrored=True)


def test_motion_embedding_ignores_padding_and_batch_neighbours():
    torch.manual_seed(0)
    model = RetrievalModel(EvaluatorConfig(d_gen=20, d_model=32, n_layers=2, n_heads=2, d_ff=64, d_emb=16))
    ev = Evaluator(model, {})
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(13, 20)), rng.normal(size=(40, 20))  # odd length: a padded half patch
    alone = ev.embed_motion([a])
    together = ev.embed_motion([a, b])
    assert np.allclose(alone[0], together[0], atol=1e-5)
    assert np.allclose(np.linalg.norm(together, axis=1), 1.0)
    assert not np.allclose(together[0], together[1])
    with pytest.raises(ValueError, match=r"x_gen must be \[T, 20\]"):
        ev.embed_motion([rng.normal(size=(5, 21))])


def test_retrieval_scores_perfect_and_random():
    rng = np.random.default_rng(0)
    e = rng.normal(size=(64, 8))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    perfect = retrieval_scores(e, e)
    assert perfect["R@1"] == 1.0 and perfect["pool"] == 32 and perfect["chance"] == pytest.approx(1 / 32)
    shuffled = retrieval_scores(e, e[rng.permutation(64)])
    assert shuffled["R@1"] < 0.2
    small = retrieval_scores(e[:5], e[:5])
    assert small["pool"] == 5 and small["R@1"] == 1.0


def test_train_evaluator_command_learns_retrieval_on_real_clips(tiny_cache, tmp_path, capsys):
    """`flowreel eval train-evaluator` on real clips: train-split retrieval far above chance, files
    round-trip without pickle, tampering is detected."""
    from flowcore.cli.main import main

    out = tmp_path / "ev"
    assert main(["eval", "train-evaluator", "--data", str(tiny_cache), "--out", str(out), "--steps", "100",
                 "--batch-size", "24", "--lr", "1e-3", "--d-model", "64", "--layers", "2", "--threads", "1",
                 "--quiet"]) == 0
    assert "| train |" in capsys.readouterr().out
    side = json.loads((out / "evaluator.json").read_text())
    assert side["format"] == "flowreel-evaluator" and side["text_encoder"]["pooling"] == "mean"
    assert (out / "evaluator.md").read_text().startswith("# Text-motion retrieval evaluator")
    tr = side["metrics"]["train"]
    print(f"tiny evaluator: train R@1 {tr['R@1']:.3f} (chance {tr['chance']:.3f}, pool {tr['pool']}), "
          f"R@3 {tr['R@3']:.3f}, loss {side['training']['history'][0]['loss']} -> {side['training']['history'][-1]['loss']}")
    assert tr["n"] >= 20 and tr["R@1"] > 3 * tr["chance"]
    assert side["training"]["history"][-1]["loss"] < 0.5 * side["training"]["history"][0]["loss"]

    ev = Evaluator.load(out)
    view = CacheView(tiny_cache)
    clips = view.clips("train")[:6]
    x = [view.gen_slice(view.clip_features(c, 60)) for c in clips]
    m1 = ev.embed_motion(x)
    t1 = ev.embed_text([view.prompts[c][0] for c in clips])
    ev2 = Evaluator.load(out / "evaluator.json", text_encoder=ev.text_encoder)
    assert np.array_equal(m1, ev2.embed_motion(x)) and np.array_equal(t1, ev2.embed_text([view.prompts[c][0] for c in clips]))
    assert (t1 * m1).sum(1).mean() > 0.3  # matching pairs are close in the shared space

    w = out / "evaluator.safetensors"
    blob = bytearray(w.read_bytes())
    blob[-1] ^= 1
    w.write_bytes(bytes(blob))
    with pytest.raises(InputError, match="sha256"):
        Evaluator.load(out)
    with pytest.raises(InputError, match="not an evaluator directory"):
        Evaluator.load(tmp_path)
