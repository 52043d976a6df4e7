"""Build a model's vocabulary (flowcore.model.vocabulary) from its training cache and choose the
out-of-vocabulary threshold on prompts that training never saw (issue 25).

Known prompts: the held-out phrasings (prompts/bandai.yaml `heldout`: other templates, other action
and style words) of every Bandai label in the training split. Unknown prompts: prompts/oov.yaml (things
no clip of the data shows). Both lists are split by a hash of the prompt into a `choose` part (2/3;
the threshold maximising balanced accuracy there, midway between the two neighbouring scores) and a
`check` part (1/3; reported, never used to choose), so the reported rates are not fitted.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from flowcore.base.errors import InputError
from flowcore.model.vocabulary import Vocabulary, check_vectors, sentence_vectors
from flowcore.training.data import (CORPORA, _prompt_file, bandai_heldout_prompts, clip_corpus, mixamo_base_name,
                                    unit_hash)

CHOOSE_FRACTION = 2 / 3


def training_labels(cache_dir: str | Path, corpora: Sequence[str] | None = None
                    ) -> tuple[list[tuple[str, str]], dict[str, list[str]], list[str]]:
    """(Bandai (content, style) labels, Mixamo motion base name -> its captions, every distinct
    caption) of the cache's training split; `corpora`: only clips of these (flowcore.training.data.CORPORA)."""
    if corpora is not None and set(corpora) - set(CORPORA):
        raise InputError(f"unknown corpora {sorted(set(corpora) - set(CORPORA))}; expected some of {', '.join(CORPORA)}")
    root = Path(cache_dir)
    try:
        prompts = json.loads((root / "prompts.json").read_text(encoding="utf-8"))
        z = np.load(root / "clips.npz", allow_pickle=False)
        split, source, name = z["split"], z["source"], z["name"]
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"not a data cache ({exc}); build it with `flowreel data build`", root) from exc
    labels: set[tuple[str, str]] = set()
    motions: dict[str, list[str]] = {}
    captions: dict[str, None] = {}
    for i in range(len(prompts)):
        if str(split[i]) != "train" or (corpora is not None and clip_corpus(str(source[i]), str(name[i])) not in corpora):
            continue
        captions.update(dict.fromkeys(prompts[i]))
        n = str(name[i])
        if str(source[i]) == "bandai":
            content, style = n.split("/")[:2]
            labels.add((content, style))
        else:
            motions.setdefault(mixamo_base_name(n.split("/")[-1]), list(prompts[i])[:3])
    return sorted(labels), dict(sorted(motions.items())), list(captions)


def label_phrasings(labels: Sequence[tuple[str, str]]) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """Actions (content -> phrasings) and styles (style -> manner phrasings) of the trained labels."""
    cfg = _prompt_file("bandai")
    contents = sorted({c for c, _ in labels})
    styles = sorted({s for _, s in labels})
    actions = {c: list(cfg["contents"].get(c, [])) for c in contents}
    manners = {s: [m for m in (cfg["styles"].get(s) or {}).get("manner", []) if m] for s in styles}
    return actions, manners


def evaluation_prompts(labels: Sequence[tuple[str, str]]) -> tuple[list[str], list[str]]:
    """(known: held-out phrasings of the trained labels, unknown: prompts/oov.yaml)."""
    known = list(dict.fromkeys(p for c, s in labels for p in bandai_heldout_prompts(c, s)))
    unknown = list(_prompt_file("oov")["unknown"])
    return known, unknown


def _part(prompts: Sequence[str], choose: bool) -> list[str]:
    return [p for p in prompts if (unit_hash("oov:" + p) < CHOOSE_FRACTION) == choose]


def choose_threshold(known_sim: np.ndarray, unknown_sim: np.ndarray) -> float:
    """The cut maximising balanced accuracy (known >= cut, unknown < cut), midway between neighbours."""
    cands = np.unique(np.concatenate([known_sim, unknown_sim]))
    mids = np.concatenate([[cands[0] - 1e-3], (cands[1:] + cands[:-1]) / 2, [cands[-1] + 1e-3]])
    best, best_cut = -1.0, float(mids[0])
    for cut in mids:
        acc = 0.5 * (np.mean(known_sim >= cut) + np.mean(unknown_sim < cut))
        if acc > best + 1e-12:
            best, best_cut = acc, float(cut)
    return round(best_cut, 4)


def build_vocabulary(cache_dir: str | Path, encoder: Any, corpora: Sequence[str] | None = None
                     ) -> tuple[Vocabulary, np.ndarray]:
    """The vocabulary of a model trained on `cache_dir`'s training split, with its caption vectors and
    the threshold chosen as the module docstring says (its rates in `selection`)."""
    labels, motions, captions = training_labels(cache_dir, corpora)
    actions, styles = label_phrasings(labels)
    vectors = sentence_vectors(encoder, captions)
    known, unknown = evaluation_prompts(labels)
    draft = Vocabulary(actions, styles, captions, 0.0, encoder.id)
    sims = {}
    for kind, prompts in (("known", known), ("unknown", unknown)):
        checks = check_vectors(prompts, sentence_vectors(encoder, prompts), draft, vectors)
        sims[kind] = {p: c.similarity for p, c in zip(prompts, checks)}
    ch = {k: np.array([v[p] for p in _part(list(v), True)]) for k, v in sims.items()}
    thr = choose_threshold(ch["known"], ch["unknown"])
    selection: dict[str, Any] = {"method": __name__, "cache": str(cache_dir), "corpora": list(corpora or CORPORA),
                                 "threshold": thr}
    for part, flag in (("choose", True), ("check", False)):
        k = np.array([sims["known"][p] for p in _part(list(sims["known"]), flag)])
        u = np.array([sims["unknown"][p] for p in _part(list(sims["unknown"]), flag)])
        selection[part] = {"known": int(k.size), "unknown": int(u.size),
                           "known_warned": float(np.mean(k < thr)) if k.size else None,
                           "unknown_warned": float(np.mean(u < thr)) if u.size else None}
    return Vocabulary(actions, styles, captions, thr, encoder.id, motions, selection), vectors
