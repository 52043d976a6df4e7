"""What a model was trained to do, and whether a prompt is near it (`flowreel prompts`, issue 25).

Why: a prompt outside the training captions comes out as some other motion, silently. A model
directory may carry `vocabulary.json` (the actions and styles it was trained on, with example
phrasings, and every distinct training caption) and `vocabulary.safetensors` (the captions' sentence
vectors, float16 [N, dim]). A prompt whose best cosine similarity to every training caption is below
the file's `threshold` is reported as unknown, naming the closest known captions.

Sentence vectors are all-MiniLM-L6-v2's own sentence embedding (sentence-transformers' pooling for
this model: the mean of the token states over the real tokens, special tokens included, L2
normalised), computed from the same per-token states the flow model is conditioned on. The threshold
is chosen on phrasings held out of training and prompts of things the data does not hold
(flowcore.evaluation.vocabulary); the numbers it was chosen with are kept in `selection`.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from flowcore.base.errors import InputError

VOCABULARY_FILE = "vocabulary.json"
VECTORS_FILE = "vocabulary.safetensors"
#: Captions named in a warning.
N_CLOSEST = 3
MAX_VOCABULARY_BYTES = 8 * 1024 * 1024


@dataclass
class Vocabulary:
    """actions / styles: label -> example phrasings (the first is the label's plain words); motions:
    other trained motions (Mixamo base names) -> their captions;
    captions: every distinct training caption; threshold: cosine similarity below which a prompt is
    unknown; encoder: the text-encoder id the vectors and threshold belong to; selection: how the
    threshold was chosen (counts, rates)."""

    actions: dict[str, list[str]]
    styles: dict[str, list[str]]
    captions: list[str]
    threshold: float
    encoder: str
    motions: dict[str, list[str]] = field(default_factory=dict)
    selection: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PromptCheck:
    """similarity: best cosine similarity to a training caption; closest: (caption, similarity),
    best first; known: similarity >= the vocabulary's threshold."""

    prompt: str
    known: bool
    similarity: float
    threshold: float
    closest: tuple[tuple[str, float], ...]

    def message(self) -> str:
        near = "; ".join(f"\"{c}\" ({s:.2f})" for c, s in self.closest)
        return (f"prompt \"{self.prompt}\" is far from everything the model was trained on (similarity "
                f"{self.similarity:.2f} < {self.threshold:.2f}); the result may be another motion. Closest "
                f"known prompts: {near}. `flowreel prompts` lists what it knows.")

    @classmethod
    def from_json(cls, prompt: str, d: Mapping[str, Any]) -> "PromptCheck":
        """The check `to_json` wrote (run.json / task.json), for its message on pages."""
        return cls(prompt, bool(d["known"]), float(d["similarity"]), float(d["threshold"]),
                   tuple((str(c["prompt"]), float(c["similarity"])) for c in d.get("closest", ())))

    def to_json(self) -> dict[str, Any]:
        return {"known": self.known, "similarity": round(self.similarity, 4), "threshold": self.threshold,
                "closest": [{"prompt": c, "similarity": round(s, 4)} for c, s in self.closest]}


def sentence_vectors(encoder: Any, prompts: Sequence[str]) -> np.ndarray:
    """Unit sentence vectors [N, dim] (float32) of `prompts` from a flowcore TextEncoder's per-token
    states (mean over real tokens, L2-normalised). The null prompt gets a zero vector."""
    out = np.zeros((len(prompts), int(encoder.dim)), dtype=np.float32)
    if not prompts:
        return out
    states, mask = encoder.encode(list(prompts))  # [N, L, dim], [N, L]
    for i in range(len(prompts)):
        r = states[i][mask[i]]
        if r.shape[0]:
            v = r.double().mean(dim=0).numpy()
            out[i] = v / max(np.linalg.norm(v), 1e-12)
    return out


def load_vocabulary(model_dir: str | Path) -> tuple[Vocabulary, np.ndarray] | None:
    """The model directory's vocabulary and caption vectors [N, dim] float32, or None when it has none."""
    d = Path(model_dir)
    path = d / VOCABULARY_FILE
    if not path.is_file():
        return None
    if path.stat().st_size > MAX_VOCABULARY_BYTES:
        raise InputError(f"vocabulary file larger than {MAX_VOCABULARY_BYTES} bytes", path)
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        vocab = Vocabulary(**{k: raw[k] for k in ("actions", "styles", "captions", "threshold", "encoder")},
                           motions=raw.get("motions", {}), selection=raw.get("selection", {}))
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"not a flowreel vocabulary file ({exc})", path) from exc
    from safetensors.numpy import load_file

    vec_path = d / VECTORS_FILE
    try:
        vectors = load_file(str(vec_path))["captions"].astype(np.float32)
    except (OSError, KeyError) as exc:
        raise InputError(f"caption vectors missing or unreadable ({exc})", vec_path) from exc
    if vectors.shape[0] != len(vocab.captions):
        raise InputError(f"{vectors.shape[0]} caption vectors for {len(vocab.captions)} captions", vec_path)
    return vocab, vectors


def save_vocabulary(vocab: Vocabulary, vectors: np.ndarray, model_dir: str | Path) -> None:
    """Write vocabulary.json and vocabulary.safetensors into `model_dir` atomically (each file,
    flowcore.base.atomic)."""
    from safetensors.numpy import save

    from flowcore.base.atomic import atomic_write_bytes

    d = Path(model_dir)
    text = json.dumps(asdict(vocab), indent=1, ensure_ascii=False) + "\n"
    atomic_write_bytes(d / VOCABULARY_FILE, text.encode("utf-8"))
    atomic_write_bytes(d / VECTORS_FILE, save({"captions": np.ascontiguousarray(vectors, dtype=np.float16)}))


def check_vectors(prompts: Sequence[str], vectors: np.ndarray, vocab: Vocabulary,
                  caption_vectors: np.ndarray, threshold: float | None = None) -> list[PromptCheck]:
    """PromptChecks of prompts whose unit vectors [N, dim] are given (the null prompt is always known)."""
    thr = vocab.threshold if threshold is None else float(threshold)
    sims = vectors @ caption_vectors.T  # [N, C] cosine similarities (unit vectors)
    out = []
    for i, p in enumerate(prompts):
        if not p.strip():
            out.append(PromptCheck(p, True, 1.0, thr, ()))
            continue
        order = np.argsort(-sims[i])[:N_CLOSEST]
        best = float(sims[i, order[0]])
        out.append(PromptCheck(p, best >= thr, best, thr,
                               tuple((vocab.captions[j], float(sims[i, j])) for j in order)))
    return out


class PromptChecker:
    """A model's vocabulary with its text encoder: `check(prompts)` -> PromptChecks."""

    def __init__(self, vocab: Vocabulary, caption_vectors: np.ndarray, encoder: Any):
        self.vocab, self.caption_vectors, self.encoder = vocab, caption_vectors, encoder

    @classmethod
    def for_model(cls, model_dir: str | Path, encoder: Any) -> "PromptChecker | None":
        """None when the model directory has no vocabulary or it belongs to another text encoder."""
        loaded = load_vocabulary(model_dir)
        if loaded is None or loaded[0].encoder != getattr(encoder, "id", loaded[0].encoder):
            return None
        return cls(loaded[0], loaded[1], encoder)

    def check(self, prompts: Sequence[str]) -> list[PromptCheck]:
        return check_vectors(prompts, sentence_vectors(self.encoder, prompts), self.vocab, self.caption_vectors)

    def summary(self) -> Mapping[str, Any]:
        return {"actions": self.vocab.actions, "styles": self.vocab.styles, "motions": self.vocab.motions,
                "captions": len(self.vocab.captions),
                "threshold": self.vocab.threshold, "selection": self.vocab.selection}
