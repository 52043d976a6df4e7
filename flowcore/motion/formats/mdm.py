"""MDM `results.npy` (motion-diffusion-model sample/generate.py): `np.save` of a dict
{motion [N, J, 3, Tmax] float (joint positions, metres for HumanML3D J=22, KIT units for J=21),
text [N] str, lengths [N] int, num_samples, num_repetitions}, stored as a pickled 0-d object array.
Member k = rep * num_samples + sample (generate.py's order), named "sampleSS_repRR" as MDM names its
videos, cropped to lengths[k] frames, with text[k] as its prompt; 20 fps (12.5 for KIT).

Safety: the pickle is read by a restricted unpickler (`SafeUnpickler`) that resolves only the
numpy array / dtype / scalar reconstructors and no builtins beyond the pickle opcodes' own
containers; any other global (os.system, builtins.eval, a class with __reduce__) is refused with an
InputError before anything runs. The stream is bounded by the file size cap (arrays.MAX_BYTES).
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from flowcore.base.errors import InputError
from flowcore.motion.formats import kit as kitfmt
from flowcore.motion.formats.arrays import MAX_BYTES, MAX_FRAMES, npy_header_of, require_finite
from flowcore.motion.formats.positions import joint_clip
from flowcore.motion.formats.registry import Format, Guess, Member, Probe, ReadOptions, register

#: (module, name) pairs the unpickler resolves: what np.save writes for arrays, dtypes and numpy scalars.
ALLOWED_GLOBALS = frozenset({
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("_codecs", "encode"),
})
KEYS = ("motion", "text", "lengths")
MAX_MEMBERS = 10_000


class SafeUnpickler(pickle.Unpickler):
    """Resolves ALLOWED_GLOBALS only; everything else raises pickle.UnpicklingError (no code runs:
    a __reduce__ payload needs its callable resolved here first)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused global {module}.{name}")


def _sniff(pr: Probe) -> Guess | None:
    if pr.npy is None or pr.npy[1] != "|O":
        return None
    return Guess(0.8, f"a pickled object .npy of shape {list(pr.npy[0])}: an MDM results.npy dict")


def load_results(path: Path) -> dict:
    """The results dict of an MDM results.npy, read with SafeUnpickler (see the module docstring)."""
    path = Path(path)
    size = path.stat().st_size
    if size > MAX_BYTES:
        raise InputError(f"is {size / 2**20:.0f} MiB, beyond the {MAX_BYTES // 2**20} MiB limit for a motion file", path)
    with open(path, "rb") as f:
        shape, dtype, _ = npy_header_of(f, path)
        if not dtype.hasobject or shape != ():
            raise InputError(f"found a .npy of shape {list(shape)}, dtype {dtype}; expected MDM's results.npy "
                             "(a pickled dict, shape [])", path)
        stream = io.BytesIO(f.read())
    try:
        obj = SafeUnpickler(stream).load()
    except pickle.UnpicklingError as exc:
        raise InputError(f"refused: the pickle asks for code outside numpy arrays and plain data ({exc}); "
                         "expected MDM's results.npy", path) from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, MemoryError, RecursionError) as exc:
        raise InputError(f"damaged pickle ({type(exc).__name__}: {exc}); expected MDM's results.npy", path) from None
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise InputError(f"holds a {type(obj).__name__}; expected MDM's results dict {{motion, text, lengths, "
                         "num_samples, num_repetitions}", path)
    missing = [k for k in KEYS if k not in obj]
    if missing:
        raise InputError(f"results dict lacks {missing} (has {sorted(map(str, obj))[:8]}); expected keys "
                         "motion, text, lengths, num_samples, num_repetitions", path)
    return obj


def _int(v: Any, key: str, path: Path) -> int:
    try:
        out = int(np.asarray(v).item())
    except (TypeError, ValueError):
        raise InputError(f"{key} is {v!r}; expected an integer", path) from None
    if out < 1:
        raise InputError(f"{key} is {out}; expected at least 1", path)
    return out


def validate(obj: dict, path: Path) -> tuple[np.ndarray, list[str], np.ndarray, int, int]:
    """(motion [N, J, 3, Tmax] float64, texts [N], lengths [N], num_samples, num_repetitions)."""
    motion = obj["motion"]
    if not isinstance(motion, np.ndarray) or motion.dtype.kind != "f" or motion.ndim != 4 or motion.shape[2] != 3 \
            or motion.shape[1] not in (21, 22):
        desc = f"shape {list(motion.shape)} {motion.dtype}" if isinstance(motion, np.ndarray) else type(motion).__name__
        raise InputError(f"motion is {desc}; expected float [N, 22 or 21, 3, Tmax] joint positions", path)
    N, J, _, Tmax = motion.shape
    if not 1 <= N <= MAX_MEMBERS or not 1 <= Tmax <= MAX_FRAMES:
        raise InputError(f"motion is [N={N}, {J}, 3, Tmax={Tmax}]; expected 1..{MAX_MEMBERS} samples of "
                         f"1..{MAX_FRAMES} frames", path)
    texts = obj["text"]
    if isinstance(texts, np.ndarray):
        texts = texts.tolist()
    if not isinstance(texts, (list, tuple)) or len(texts) != N or not all(isinstance(t, str) for t in texts):
        raise InputError(f"text must be {N} strings (one per motion), got "
                         f"{len(texts) if isinstance(texts, (list, tuple)) else type(texts).__name__}", path)
    lengths = np.asarray(obj["lengths"])
    if lengths.dtype.kind not in "iu" or lengths.shape != (N,):
        raise InputError(f"lengths is {list(lengths.shape)} {lengths.dtype}; expected {N} integers", path)
    if np.any(lengths < 1) or np.any(lengths > Tmax):
        bad = int(np.argmax((lengths < 1) | (lengths > Tmax)))
        raise InputError(f"lengths[{bad}] is {int(lengths[bad])}; expected 1..{Tmax} (the motion's frames)", path)
    ns = _int(obj.get("num_samples", N), "num_samples", path)
    nr = _int(obj.get("num_repetitions", 1), "num_repetitions", path)
    if ns * nr != N:
        raise InputError(f"num_samples {ns} x num_repetitions {nr} = {ns * nr}, but motion holds {N}", path)
    return require_finite(motion.astype(np.float64), path, "joint positions"), list(texts), lengths, ns, nr


def _read(path: Path, opt: ReadOptions) -> list[Member]:
    motion, texts, lengths, ns, nr = validate(load_results(path), path)
    J = motion.shape[1]
    out = []
    for k in range(motion.shape[0]):
        rep, sample = divmod(k, ns)
        pos = np.transpose(motion[k], (2, 0, 1))[: int(lengths[k])]  # [T, J, 3]
        if J == 22:
            clip, meta = joint_clip(pos, path, opt, fps=20.0, cm_per_unit=100.0, skeleton="smpl22")
        else:
            clip, meta = kitfmt.kit_clip(pos, path, opt)
        meta.update({"mdm": {"sample": sample, "repetition": rep, "num_samples": ns, "num_repetitions": nr}})
        out.append(Member(name=f"sample{sample:02d}_rep{rep:02d}", joints=clip, prompt=texts[k].strip() or None,
                          meta=meta))
    return out


register(Format("mdm", (".npy",), "MDM results.npy: pickled dict {motion [N, J, 3, Tmax], text, lengths, "
                "num_samples, num_repetitions}; one member per sample, restricted unpickler", read=_read,
                sniff=_sniff))
