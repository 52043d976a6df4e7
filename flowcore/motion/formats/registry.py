"""The motion-format registry: one reader/writer module per format, registered by name.

Why one registry (like trimesh's `exchange/`): `flowreel render`, `flowreel convert`, job `import`
tasks and the `source` of edit/retarget tasks all read "a motion file"; each format is a small module
(`humanml3d.py`, `mdm.py`, ...) that calls `register(Format(...))` at import, and every caller goes
through `read_members` / `write_motion` here, so a new format appears everywhere at once.

A reader returns a list of `Member`s (one per motion in the file: a BVH has one, MDM's results.npy one
per sample x repetition). A member holds either a flowcore `Motion` (formats with rotations) or a
`JointClip` (position-only formats: joints [T, J, 3] cm, Y up, + parents + names + fps), which
`flowcore.motion.formats.load` turns into a Motion by fitting rotations (flowcore.motion.ikfit).
"""

from __future__ import annotations

import tokenize
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from flowcore.base.errors import InputError

#: What numpy's .npy header parser raises on a damaged header (its tokenizer raises TokenError).
HEADER_ERRORS = (ValueError, OSError, EOFError, SyntaxError, TypeError, tokenize.TokenError, RecursionError)


@dataclass(frozen=True)
class ReadOptions:
    """What the user told us about a file (CLI options / job keys). None = use the format's default.

    fps: frames per second (overrides the format's convention); up: "auto" | "y" | "z"; scale: multiply
    lengths by this to get the format's native unit (None: the format's convention or detection);
    body_model: folder of SMPL-family model files; mean/std: .npy files undoing a model's feature
    normalisation (HumanML3D 263); topology / topology_map: BVH rig mapping (flowcore.motion.topology)."""

    fps: float | None = None
    up: str = "auto"
    scale: float | None = None
    body_model: str | None = None
    mean: str | None = None
    std: str | None = None
    topology: str | None = None
    topology_map: str | None = None


@dataclass
class JointClip:
    """Joint positions without rotations: positions [T, J, 3] float64 cm, Y up (the flowreel
    convention: readers convert units and axes and say what they assumed in `meta["assumed"]`);
    joint_names [J]; parents [J] (parents[0] == -1); fps; `skeleton` names a known joint set
    ("smpl22", "kit21") the IK fitter knows roles for (flowcore.motion.ikfit)."""

    positions: np.ndarray
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    fps: float
    skeleton: str = ""


@dataclass
class Member:
    """One motion of a file. Exactly one of `motion` / `joints` is set. `name`: "" for a file's only
    motion, else a file-name-safe member name ("sample00_rep00"); `prompt`: its text, if the file has
    one; `meta`: JSON-able facts (what was detected / assumed) merged into the motion's meta; `extra`:
    format-specific non-JSON data (e.g. SMPL body-surface vertices [T, V, 3] cm and faces [F, 3])."""

    name: str = ""
    motion: Any = None  # flowcore.motion.motion.Motion
    joints: JointClip | None = None
    prompt: str | None = None
    meta: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Probe:
    """What a sniffer may look at, read once and bounded: `head` (first 4 KiB), `npy` (shape, dtype
    str) of a .npy header or None, `zip_names` (member names of a zip/.npz) or None."""

    path: Path
    head: bytes
    npy: tuple[tuple[int, ...], str] | None
    zip_names: tuple[str, ...] | None


@dataclass(frozen=True)
class Guess:
    """A sniffer's answer: `score` 1.0 = certain (a magic number, the format's own keys; no warning),
    below 1 = guessed from shape (an InputWarning names the guess); `reason` says what was seen."""

    score: float
    reason: str


Reader = Callable[[Path, ReadOptions], "list[Member]"]
Writer = Callable[[Any, Path, Mapping[str, Any]], dict]
Sniffer = Callable[[Probe], "Guess | None"]


@dataclass(frozen=True)
class Format:
    """A registered format. `suffixes` lower-case, longest first matters (".bvh.gz"); `read` /
    `write` may be None (read-only or write-only formats); `sniff` recognises content; `summary` is
    one line for --help and errors (shape, units, axes, fps)."""

    name: str
    suffixes: tuple[str, ...]
    summary: str
    read: Reader | None = None
    write: Writer | None = None
    sniff: Sniffer | None = None


_FORMATS: dict[str, Format] = {}


def register(fmt: Format) -> Format:
    """Add (or replace, for reloads) a format under its name."""
    _FORMATS[fmt.name] = fmt
    return fmt


def formats() -> dict[str, Format]:
    """name -> Format, every registered format (importing the package registers the built-ins)."""
    return dict(_FORMATS)


def get_format(name: str, path: str | Path | None = None) -> Format:
    if name not in _FORMATS:
        raise InputError(f"unknown motion format {name!r}; expected auto or one of {', '.join(sorted(_FORMATS))}",
                         path)
    return _FORMATS[name]


def suffix_of(path: str | Path) -> str:
    """The longest registered suffix `path` ends with (".bvh.gz" before ".gz"), else its last suffix."""
    name = Path(path).name.lower()
    known = sorted({s for f in _FORMATS.values() for s in f.suffixes}, key=len, reverse=True)
    for s in known:
        if name.endswith(s):
            return s
    return Path(path).suffix.lower()


def formats_for_suffix(suffix: str, writing: bool = False) -> list[Format]:
    return [f for f in _FORMATS.values() if suffix in f.suffixes and (f.write if writing else f.read)]


# ---------------------------------------------------------------------- probing (bounded reads)
HEAD_BYTES = 4096


def npy_header(path: Path) -> tuple[tuple[int, ...], str] | None:
    """(shape, dtype.str) from a .npy header without reading the data, or None if not a .npy."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(f)
            elif version in ((2, 0), (3, 0)):
                shape, _, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                return None
    except HEADER_ERRORS:
        return None
    return tuple(int(s) for s in shape), dtype.str if dtype.fields is None else "|V"


def probe(path: Path) -> Probe:
    try:
        with open(path, "rb") as f:
            head = f.read(HEAD_BYTES)
    except FileNotFoundError:
        raise InputError("motion file not found", path) from None
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", path) from None
    npy = npy_header(path) if head.startswith(b"\x93NUMPY") else None
    names = None
    if head.startswith(b"PK"):
        try:
            with zipfile.ZipFile(path) as z:
                names = tuple(z.namelist()[:10000])
        except (zipfile.BadZipFile, OSError, ValueError):
            names = None
    return Probe(path, head, npy, names)


def detect(path: Path, candidates: Sequence[Format] | None = None) -> tuple[Format, Guess]:
    """The best-scoring format for `path`'s content (suffix formats first on ties). InputError when no
    sniffer recognises it, naming what was found and what each format expects."""
    pr = probe(path)
    suffix = suffix_of(path)
    pool = list(candidates) if candidates is not None else list(_FORMATS.values())
    best: tuple[float, int, Format, Guess] | None = None
    for fmt in pool:
        if fmt.sniff is None or fmt.read is None:
            continue
        g = fmt.sniff(pr)
        if g is None or g.score <= 0:
            continue
        key = (g.score, int(suffix in fmt.suffixes))
        if best is None or key > best[:2]:
            best = (key[0], key[1], fmt, g)
    if best is None:
        raise InputError(f"{describe_content(pr)}; expected one of: " + "; ".join(
            f"{f.name} ({f.summary})" for f in pool if f.read is not None), path)
    return best[2], best[3]


def describe_content(pr: Probe) -> str:
    """A short 'found ...' phrase for error messages."""
    if pr.npy is not None:
        return f"found a .npy array of shape {list(pr.npy[0])}, dtype {pr.npy[1]}"
    if pr.zip_names is not None:
        return f"found a zip/.npz with members {sorted(pr.zip_names)[:8]}"
    if not pr.head:
        return "found an empty file"
    if pr.head.startswith(b"\x93NUMPY"):
        return "found a damaged .npy header"
    if pr.head[:2] == b"\x1f\x8b":
        return "found gzip data"
    return f"found content starting {pr.head[:24]!r}"
