"""Training data: BVH folders + labels -> a feature cache on disk, and windows from it.

`build_cache(data_root, out)` reads the two shared datasets (Bandai-Namco 2 and the Mixamo
character set), maps every clip onto the flowreel22 topology (flowcore.motion.loading.load_motion),
resamples it to one model frame rate, encodes it as x = [x_gen ; x_ret] (flowcore.model.features),
attaches prompts and a deterministic split, and writes (ARCHITECTURE.md, "flowcore/training/data.py"):

    clips.npz     features [N_frames, D] f32 (clips concatenated), clip_start [C], clip_len [C],
                  skel_cond [C, 12J] f32, split [C] (train/val/test), source [C], character [C],
                  plus name [C] (motion), group [C] (split unit), mirrored [C] bool,
                  offsets [C, J, 3] f32 (each clip's T-pose skeleton, for decoding/evaluation),
                  joint_names [J], parents [J], fps
    prompts.json  per clip (same order) a list of phrasings
    stats.npz     mean [D], std [D] (train frames), skel_mean [12J], skel_std [12J] (unique train
                  skeletons), kinds [D] (channel kind labels)
    summary.json  counts per split (clips, frames, hours, characters, motions), held-out
                  characters and motions, options, build time, topology and default skeleton

so that training never parses BVH. `MotionWindows(cache_dir, split, window, seed)` serves
normalised random crops with padding masks.

Frame rate: 30 fps by default. Bandai is captured at 30 fps (used as is, nothing interpolated) and
Mixamo at 60 fps (exactly every other frame, no interpolation either); 30 fps is also SnapMoGen's
rate, the benchmark layout x_gen comes from, and it halves sequence length (the transformer's cost
is quadratic in frames on a CPU-sized model) while keeping foot contacts (~100 ms) several frames
long. 20 fps (HumanML3D) would need fractional resampling of Bandai and lose the fast waves.
Other rates work: `Motion.resampled` slerps rotations and interpolates the root at any ratio.

Splits are deterministic and independent of which other files are present (hash of a key, not
a shuffle): Bandai by take (hash of content/style/take: ~10% test, ~5% val); Mixamo by motion
(hash of the base name, so "Idle" and "Idle (1)" fall together) AND by character (every clip of
a held-out character is test). Settings live in flowcore/training/prompts/mixamo.yaml.

The data root is always an argument; no dataset path is written in code.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import re
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

import numpy as np
import torch
import yaml

from flowcore.base.errors import FlowreelError, InputError

if TYPE_CHECKING:
    from flowcore.motion.motion import Motion
    from flowcore.motion.skeleton import Skeleton
    from flowcore.training.augment import SkeletonAugment

PROMPT_DIR = Path(__file__).resolve().parent / "prompts"
TOPOLOGY = "flowreel22"
DEFAULT_FPS = 30.0
DEFAULT_WINDOW = 120
SPLITS = ("train", "val", "test")
BANDAI_TEST, BANDAI_VAL = 0.10, 0.05
CACHE_FORMAT = "flowreel-data-cache"
CACHE_VERSION = 2  # 2: features in hip heights on the world floor (flowcore.model.features REPRESENTATION)

# Normalisation floors per channel kind (feature units; lengths in hip heights, so 0.01 is 1 cm on a
# 100 cm hip height): std = max(std, floor, 0.1 * median std of
# the kind). Channels that are constant by construction (the root's ric x/z, the heading row's
# fixed 6D entries) end up as 0 after normalisation instead of blowing up. 6D entries are bounded
# in [-1, 1]; their floor of 0.05 caps a rare full turn of a nearly still joint (lying down in
# Mixamo, while Bandai-dominated statistics barely move) at ~20 std instead of ~40, and keeps the
# quadratic cos-like entries of near-identity rotations (std ~0.02) from being up-weighted 50x.
STD_FLOORS = {
    "yaw_vel": 1e-3, "root_vel": 5e-4, "root_y": 0.01, "rot6d": 0.05, "pos": 5e-3, "vel": 5e-4,
    "ret_pos": 5e-3, "ret_rot6d": 0.05, "ret_vel": 5e-4,
}
STD_REL_FLOOR = 0.1
SKEL_STD_FLOOR = 0.01  # hip heights (1 cm on a 100 cm hip height); the constant rotation/velocity channels of S too


# ====================================================================== small utilities


from flowcore.base.atomic import atomic_write, atomic_write_json  # noqa: E402


def unit_hash(key: str) -> float:
    """Deterministic hash of a string into [0, 1) (sha256; independent of PYTHONHASHSEED)."""
    return int(hashlib.sha256(key.encode("utf-8")).hexdigest()[:13], 16) / float(16**13)


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_json(path, obj)


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


@lru_cache(maxsize=8)
def _prompt_file(name: str) -> dict[str, Any]:
    path = PROMPT_DIR / f"{name}.yaml"
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except (OSError, yaml.YAMLError) as exc:
        raise InputError(f"cannot read prompt file: {exc}", path) from exc
    if not isinstance(data, dict):
        raise InputError("expected a mapping", path)
    return data


# ====================================================================== prompts

_SIDE_RE = re.compile(r"\b(left|right|Left|Right|LEFT|RIGHT)\b")
_SIDE_SWAP = {"left": "right", "right": "left", "Left": "Right", "Right": "Left", "LEFT": "RIGHT", "RIGHT": "LEFT"}


def mirror_text(text: str) -> str:
    """Swap the words left <-> right (case kept): the prompt of a mirrored clip."""
    return _SIDE_RE.sub(lambda m: _SIDE_SWAP[m.group(0)], text)


def _tidy(s: str) -> str:
    s = re.sub(r"\s+", " ", s).strip()
    return re.sub(r"\s+([,.])", r"\1", s)


def bandai_prompts(content: str, style: str, mirrored: bool = False) -> list[str]:
    """All distinct phrasings of a Bandai (content, style) label from prompts/bandai.yaml."""
    cfg = _prompt_file("bandai")
    path = PROMPT_DIR / "bandai.yaml"
    try:
        actions = cfg["contents"][content]
        st = cfg["styles"][style]
    except KeyError as exc:
        raise InputError(f"no phrasing for Bandai label {exc.args[0]!r}; expected a key under "
                         "`contents` / `styles`", path) from None
    out: list[str] = []
    for tpl in cfg["templates"]:
        for action in actions:
            if "{subject}" in tpl:
                fills = [dict(subject=s, manner="") for s in st.get("subject") or []]
            else:
                fills = [dict(subject="", manner=m) for m in st.get("manner") or [""]]
            for f in fills:
                out.append(_tidy(tpl.format(action=action, **f)))
    out = list(dict.fromkeys(out))
    return [mirror_text(p) for p in out] if mirrored else out


def bandai_heldout_prompts(content: str, style: str) -> list[str]:
    """Phrasings of a Bandai label that training never sees (prompts/bandai.yaml `heldout`): held-out
    templates with the training words, and the training templates with held-out words. [] when the
    file has none for this label."""
    cfg = _prompt_file("bandai")
    ho = cfg.get("heldout") or {}
    acts_tr = cfg["contents"].get(content, [])
    mans_tr = [m for m in (cfg["styles"].get(style) or {}).get("manner") or [""]]
    acts_ho = list((ho.get("contents") or {}).get(content, []))
    mans_ho = list((ho.get("styles") or {}).get(style, []))
    out: list[str] = []
    for tpl in ho.get("templates") or []:
        out += [_tidy(tpl.format(action=a, manner=m)) for a in acts_tr[:1] for m in mans_tr[:2]]
    for tpl in ("a person {action} {manner}", "{action} {manner}"):
        out += [_tidy(tpl.format(action=a, manner=m)) for a in acts_ho for m in (mans_ho or mans_tr[:1])]
    train = set(bandai_prompts(content, style)) if content in cfg["contents"] and style in cfg["styles"] else set()
    return [p for p in dict.fromkeys(out) if p and p not in train]


_COPY_RE = re.compile(r"\s*\(\d+\)\s*$")


def mixamo_base_name(stem: str) -> str:
    """'Standing Torch Idle 02' -> 'Standing Torch Idle'; 'Idle (1)' -> 'Idle'; 'Troca 1' -> 'Troca'.

    Copy suffixes and take numbers are removed (numbers with a leading zero anywhere, a bare number
    at the end unless it is an angle listed in `degree_numbers`)."""
    cfg = _prompt_file("mixamo")
    degrees = {str(d) for d in cfg.get("degree_numbers", [])}
    s = _COPY_RE.sub("", stem).strip()
    toks = s.split()
    toks = [t for t in toks if not re.fullmatch(r"0\d+", t)]
    while len(toks) > 1 and re.fullmatch(r"\d+", toks[-1]) and toks[-1] not in degrees:
        toks.pop()
    return " ".join(toks)


def clean_motion_name(stem: str) -> str:
    """A Mixamo file name as a lower-case phrase: copy suffix / take numbers removed, camel case
    split, abbreviations expanded, angles as 'N degrees'."""
    cfg = _prompt_file("mixamo")
    abbrev = {str(k): str(v) for k, v in (cfg.get("abbreviations") or {}).items()}
    degrees = {str(d) for d in cfg.get("degree_numbers", [])}
    base = mixamo_base_name(stem).replace("_", " ").replace("-", " ")
    words: list[str] = []
    for tok in base.split():
        if tok in abbrev:
            words.append(abbrev[tok])
            continue
        if tok in degrees:
            words.append(f"{tok} degrees")
            continue
        words.extend(re.sub(r"(?<=[a-z])(?=[A-Z])", " ", tok).split())
    return _tidy(" ".join(words).lower())


def mixamo_described() -> list[str]:
    """Base names of the Mixamo motions with hand-written descriptions (prompts/mixamo.yaml), sorted."""
    return sorted((_prompt_file("mixamo").get("descriptions") or {}).keys())


def mixamo_prompts(stem: str, mirrored: bool = False) -> list[str]:
    """Prompts of a Mixamo motion file stem: hand-written descriptions (prompts/mixamo.yaml) plus
    the templates filled with the cleaned name."""
    cfg = _prompt_file("mixamo")
    base = mixamo_base_name(stem)
    name = clean_motion_name(stem)
    article = "an" if name[:1] in "aeiou" else "a"
    out = [str(d) for d in (cfg.get("descriptions") or {}).get(base, [])]
    out += [_tidy(t.format(name=name, article=article)) for t in cfg.get("templates", ["{name}"])]
    out = list(dict.fromkeys(p for p in out if p))
    return [mirror_text(p) for p in out] if mirrored else out


# ====================================================================== clip discovery and splits


@dataclass
class ClipSpec:
    """One source file to turn into a clip."""

    source: str          # "bandai" | "mixamo"
    path: str
    character: str
    name: str            # Bandai "content/style/take", Mixamo file stem
    group: str           # split unit: Bandai "content/style/take", Mixamo base name
    split: str
    labels: dict[str, Any] = field(default_factory=dict)


def bandai_split(content: str, style: str, take: str) -> str:
    """Deterministic split of one Bandai take (~85/5/10 train/val/test)."""
    u = unit_hash(f"bandai/{content}/{style}/{take}")
    return "test" if u < BANDAI_TEST else ("val" if u < BANDAI_TEST + BANDAI_VAL else "train")


def mixamo_split(base_name: str, character: str, holdout_characters: Iterable[str],
                 test_fraction: float | None = None, val_fraction: float | None = None) -> str:
    """Deterministic split of a Mixamo clip: held-out characters are test; motions (by base name)
    go to test / val by hash; test wins over val."""
    sp = _prompt_file("mixamo").get("split") or {}
    tf = float(sp.get("test_fraction", 0.10) if test_fraction is None else test_fraction)
    vf = float(sp.get("val_fraction", 0.05) if val_fraction is None else val_fraction)
    u = unit_hash(f"mixamo/{base_name}")
    if character in set(holdout_characters) or u < tf:
        return "test"
    return "val" if u < tf + vf else "train"


_BANDAI_RE = re.compile(r"^dataset-(?P<ds>[12])_(?P<content>.+)_(?P<style>[a-z-]+?)_(?P<take>\d+)\.bvh(\.gz)?$")
#: The Bandai-Namco datasets read, by folder under the data root, with the dataset number of their file
#: names. Dataset 1's takes are named "b1-NNN" so that they never collide with dataset 2's (both have
#: walk/normal/001, ...); labels are one vocabulary (prompts/bandai.yaml).
BANDAI_DATASETS = {"bandai2": "2", "bandai1": "1"}
#: Each dataset's styles (its cfg/style_label.txt), for evaluations that choose among one dataset's styles.
BANDAI_STYLES = {
    "bandai2": ("active", "elderly", "exhausted", "feminine", "masculine", "normal", "youthful"),
    "bandai1": ("normal", "happy", "sad", "angry", "proud", "not-confident", "masculinity", "feminine", "childish",
                "old", "tired", "active", "musical", "giant", "chimpira"),
}


def _read_label_list(path: Path, prefix: str = "dataset-2_") -> list[str]:
    try:
        lines = path.read_text(encoding="utf-8").split()
    except OSError as exc:
        raise InputError(f"cannot read Bandai label list: {exc}", path) from exc
    return [ln.strip().removeprefix(prefix) for ln in lines if ln.strip()]


CORPORA = ("bandai1", "bandai2", "mixamo")


def clip_corpus(source: str, name: str) -> str:
    """Which collection a cached clip came from: bandai1 / bandai2 (by the take's "b1-" mark) or mixamo."""
    if source != "bandai":
        return source
    take = name.split("/")[2] if name.count("/") >= 2 else ""
    return "bandai1" if take.startswith("b1-") else "bandai2"


def bandai_take_key(dataset: str, take: str) -> str:
    """The take as stored in clip names: "001" for dataset 2 (unchanged, so its splits stay), "b1-001" for 1."""
    return take if dataset == "2" else f"b{dataset}-{take}"


def find_bandai(data_root: str | Path) -> list[ClipSpec]:
    """Bandai clips under `<data_root>/bandai2/data` and `<data_root>/bandai1/data`, with labels from
    their .json + cfg/*.txt. Names are "content/style/take" (dataset 1: take "b1-NNN")."""
    specs = []
    for folder, ds in BANDAI_DATASETS.items():
        specs += _find_bandai_dataset(Path(data_root) / folder, ds)
    return specs


def _find_bandai_dataset(root: Path, ds: str) -> list[ClipSpec]:
    data_dir = root / "data"
    if not data_dir.is_dir():
        return []
    prefix = f"dataset-{ds}_"
    contents = _read_label_list(root / "cfg" / "content_label.txt", prefix)
    styles = _read_label_list(root / "cfg" / "style_label.txt", prefix)
    specs = []
    for p in sorted(data_dir.glob("*.bvh*")):
        m = _BANDAI_RE.match(p.name)
        if not m or m.group("ds") != ds or p.suffix not in (".gz", ".bvh"):
            continue
        content, style, take = m.group("content"), m.group("style"), m.group("take")
        label_path = p.with_name(p.name.split(".bvh")[0] + ".json")
        if label_path.is_file():
            try:
                lab = json.loads(label_path.read_text(encoding="utf-8"))
                content, style = contents[int(lab["content"])], styles[int(lab["style"])]
            except (ValueError, KeyError, IndexError, TypeError) as exc:
                raise InputError(f"bad Bandai label file ({exc}); expected {{\"content\": i, \"style\": j}}",
                                 label_path) from None
            if (content, style) != (m.group("content"), m.group("style")):
                raise InputError(f"label {content}/{style} disagrees with the file name", label_path)
        tk = bandai_take_key(ds, take)
        key = f"{content}/{style}/{tk}"
        specs.append(ClipSpec("bandai", str(p), "bandai", key, key, bandai_split(content, style, tk),
                              {"content": content, "style": style, "take": tk, "dataset": ds}))
    return specs


def find_mixamo(data_root: str | Path, characters: Sequence[str] | None = None,
                holdout_characters: Sequence[str] | None = None) -> list[ClipSpec]:
    """Mixamo clips `<data_root>/mixamo/{Character}/{Motion}.bvh.gz` (the `tpose` folder and the
    `skip` names of prompts/mixamo.yaml excluded)."""
    root = Path(data_root) / "mixamo"
    if not root.is_dir():
        return []
    cfg = _prompt_file("mixamo")
    skip = set(cfg.get("skip") or [])
    if holdout_characters is None:
        holdout_characters = list((cfg.get("split") or {}).get("holdout_characters", []))
    chars = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != "tpose")
    if characters:
        missing = sorted(set(characters) - set(chars))
        if missing:
            raise InputError(f"Mixamo characters {missing} not found; available: {', '.join(chars)}", root)
        chars = [c for c in chars if c in set(characters)]
    specs = []
    for c in chars:
        for p in sorted((root / c).glob("*.bvh*")):
            stem = p.name.split(".bvh")[0]
            if stem in skip:
                continue
            base = mixamo_base_name(stem)
            specs.append(ClipSpec("mixamo", str(p), c, stem, base,
                                  mixamo_split(base, c, holdout_characters), {"motion": stem}))
    return specs


# ====================================================================== motion operations


def mirror_skeleton(skeleton: "Skeleton") -> "Skeleton":
    """Left/right mirror image of a skeleton (X negated, left and right bones swapped)."""
    sigma = skeleton.mirror_map()
    M = np.diag([-1.0, 1.0, 1.0])
    off = np.asarray(skeleton.offsets)[sigma] @ M
    name = skeleton.name[:-7] if skeleton.name.endswith("_mirror") else skeleton.name + "_mirror"
    return skeleton.with_offsets(off, name)


def mirror_motion(motion: "Motion") -> "Motion":
    """Left/right mirror (reflection x -> -x, left and right joints swapped). Exact: the mirrored
    motion's world positions are M @ p_sigma(j) of the original, on the mirrored skeleton."""
    from flowcore.motion.motion import Motion

    sk = motion.skeleton
    sigma = sk.mirror_map()
    for j, p in enumerate(sk.parents):
        if p >= 0 and sk.parents[sigma[j]] != sigma[p]:
            raise InputError(f"skeleton {sk.name!r} is not left/right symmetric at joint {sk.joint_names[j]}")
    M = np.diag([-1.0, 1.0, 1.0])
    local = np.asarray(motion.local_rot, dtype=np.float64)[:, sigma]
    local = M @ local @ M
    root = np.asarray(motion.root_pos, dtype=np.float64) @ M
    contacts = None if motion.contacts is None else np.asarray(motion.contacts)[:, [2, 3, 0, 1]]
    meta = dict(motion.meta)
    meta["mirrored"] = not bool(meta.get("mirrored", False))
    return Motion(skeleton=mirror_skeleton(sk), local_rot=local, root_pos=root, fps=motion.fps,
                  meta=meta, contacts=contacts)


# ====================================================================== building the cache


def _load_clip(spec: ClipSpec) -> "Motion":
    from flowcore.motion.loading import load_motion

    return load_motion(spec.path, topology=TOPOLOGY)


def _worker_init() -> None:
    torch.set_num_threads(1)


def process_clip(spec: ClipSpec, fps: float, mirror: bool) -> list[dict[str, Any]]:
    """Load, resample, (mirror,) encode one file. Returns one record per produced clip."""
    from flowcore.model.features import encode, skeleton_condition

    motion = _load_clip(spec).resampled(fps)
    if motion.local_rot.shape[0] < 3:
        raise InputError(f"clip too short after resampling to {fps} fps ({motion.local_rot.shape[0]} frames)",
                         spec.path)
    out = []
    for mirrored in ((False, True) if mirror else (False,)):
        m = mirror_motion(motion) if mirrored else motion
        x = encode(m)
        if not np.all(np.isfinite(x)):
            raise InputError("features are not finite", spec.path)
        if spec.source == "bandai":
            prompts = bandai_prompts(spec.labels["content"], spec.labels["style"], mirrored)
        else:
            prompts = mixamo_prompts(spec.name, mirrored)
        out.append({
            "x": x, "skel": skeleton_condition(m.skeleton), "offsets": np.asarray(m.skeleton.offsets, np.float32),
            "mirrored": mirrored, "prompts": prompts, "source": spec.source, "character": spec.character,
            "name": spec.name, "group": spec.group, "split": spec.split,
            "joint_names": list(m.skeleton.joint_names), "parents": list(m.skeleton.parents),
        })
    return out


def _process_job(job: tuple[ClipSpec, float, bool]) -> tuple[ClipSpec, list[dict[str, Any]] | None, str | None]:
    spec, fps, mirror = job
    try:
        return spec, process_clip(spec, fps, mirror), None
    except (FlowreelError, ValueError, KeyError, IndexError) as exc:
        return spec, None, f"{type(exc).__name__}: {exc}"


def compute_feature_stats(features: np.ndarray, kinds: np.ndarray, rows: np.ndarray | None = None,
                          chunk: int = 65536) -> dict[str, np.ndarray]:
    """Per-channel mean/std over `features[rows]` ([N, D]), float64 accumulation, with floors
    (STD_FLOORS, STD_REL_FLOOR). Contacts use mean 0.5, std 0.5 (maps {0, 1} to {-1, +1})."""
    D = features.shape[1]
    idx = np.arange(len(features)) if rows is None else np.asarray(rows)
    if len(idx) == 0:
        raise InputError("no training frames to compute normalisation statistics from")
    s = np.zeros(D)
    s2 = np.zeros(D)
    mean0 = features[idx[: min(len(idx), 4096)]].astype(np.float64).mean(0)  # shift for stability
    for k in range(0, len(idx), chunk):
        blk = features[idx[k:k + chunk]].astype(np.float64) - mean0
        s += blk.sum(0)
        s2 += (blk * blk).sum(0)
    n = float(len(idx))
    mean = mean0 + s / n
    var = np.maximum(s2 / n - (s / n) ** 2, 0.0)
    raw = np.sqrt(var)
    std = raw.copy()
    floored = {}
    for kind, fl in STD_FLOORS.items():
        sel = kinds == kind
        if not sel.any():
            continue
        med = float(np.median(raw[sel]))
        floor = max(fl, STD_REL_FLOOR * med)
        floored[kind] = int((raw[sel] < floor).sum())
        std[sel] = np.maximum(raw[sel], floor)
    sel = kinds == "contact"
    mean[sel], std[sel] = 0.5, 0.5
    return {"mean": mean, "std": std, "raw_std": raw, "floored": floored}  # type: ignore[dict-item]


def compute_skeleton_stats(skel: np.ndarray) -> dict[str, np.ndarray]:
    """Mean/std of skeleton conditions over the *distinct* skeletons given ([N, 12J]; duplicates
    removed at 1e-5 hip heights), so that the one Bandai skeleton does not dominate; std floored at
    SKEL_STD_FLOOR."""
    uniq = np.unique(np.round(np.asarray(skel, np.float64), 5), axis=0)
    mean = uniq.mean(0)
    std = np.maximum(uniq.std(0), SKEL_STD_FLOOR)
    return {"skel_mean": mean, "skel_std": std, "n_unique": np.array(len(uniq))}


def _select_limit(specs: list[ClipSpec], limit: int | None, by_group: bool) -> list[ClipSpec]:
    """A deterministic subset: `limit` clips (Bandai) or groups (Mixamo motions, kept on every
    selected character) in hash order, starting with one from each split present, so that even
    a small build has train, val and test data and covers many labels."""
    if limit is None:
        return specs
    key = (lambda s: s.group) if by_group else (lambda s: s.name)
    split_of: dict[str, str] = {}
    for s in specs:  # a group's split ignores held-out characters (those are test anyway)
        if split_of.get(key(s), "test") == "test":
            split_of[key(s)] = s.split
    order = sorted(split_of, key=lambda g: unit_hash("limit/" + g))
    chosen: list[str] = []
    for sp in SPLITS:
        first = next((g for g in order if split_of[g] == sp), None)
        if first is not None and len(chosen) < limit:
            chosen.append(first)
    chosen += [g for g in order if g not in set(chosen)][: max(0, limit - len(chosen))]
    keep = set(chosen)
    return [s for s in specs if key(s) in keep]


def _git_version() -> str | None:
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parents[2],
                           capture_output=True, text=True, timeout=5)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def build_cache(data_root: str | Path, out: str | Path, fps: float = DEFAULT_FPS, window: int = DEFAULT_WINDOW,
                limit: int | None = None, mirror: bool | Sequence[str] = False, workers: int = 2,
                sources: Sequence[str] = ("bandai", "mixamo"), characters: Sequence[str] | None = None,
                holdout_characters: Sequence[str] | None = None, strict: bool = False,
                progress: bool = True) -> dict[str, Any]:
    """Build the training cache in `out` (see module doc); returns the summary dict.

    `limit`: at most N Bandai clips and N Mixamo motions (each on every selected character).
    `mirror`: True (all sources) or a list of sources whose clips also get their mirror image.
    `characters`: Mixamo characters to use (default all). `holdout_characters`: Mixamo characters
    kept entirely for test (default from prompts/mixamo.yaml). Unreadable files are skipped and
    listed in the summary (`strict=True` makes the first one an error)."""
    from tqdm import tqdm

    from flowcore.model.features import FeatureLayout

    t0 = time.time()
    data_root = Path(data_root)
    if not data_root.is_dir():
        raise InputError("data root not found (expected a folder with bandai2/ and/or mixamo/)", data_root)
    if window < 2:
        raise InputError(f"--window must be at least 2 frames, got {window}")
    unknown = sorted(set(sources) - {"bandai", "mixamo"})
    if unknown:
        raise InputError(f"unknown sources {unknown}; expected bandai, mixamo")
    if holdout_characters is None:
        holdout_characters = list((_prompt_file("mixamo").get("split") or {}).get("holdout_characters", []))
    specs: list[ClipSpec] = []
    if "bandai" in sources:
        specs += _select_limit(find_bandai(data_root), limit, by_group=False)
    if "mixamo" in sources:
        specs += _select_limit(find_mixamo(data_root, characters, holdout_characters), limit, by_group=True)
    if not specs:
        raise InputError("no motion files found (expected bandai2/data/*.bvh.gz and/or mixamo/<Character>/*.bvh.gz)",
                         data_root)

    mirror_sources = set(sources) if mirror is True else set(mirror or ())
    if mirror_sources - set(sources):
        raise InputError(f"--mirror names sources {sorted(mirror_sources - set(sources))} that are not built; "
                         f"expected some of {', '.join(sources)}")
    jobs = [(s, float(fps), s.source in mirror_sources) for s in specs]
    records: list[dict[str, Any]] = []
    skipped: list[dict[str, str]] = []
    bar = tqdm(total=len(jobs), desc="data build", unit="file", disable=not progress, file=sys.stderr)
    try:
        with contextlib.ExitStack() as stack:
            if workers > 1 and len(jobs) > 1:
                import multiprocessing as mp

                pool = stack.enter_context(mp.get_context("fork").Pool(workers, initializer=_worker_init))
                results = pool.imap(_process_job, jobs, chunksize=4)
            else:
                results = map(_process_job, jobs)
            for spec, recs, err in results:
                if err is not None:
                    if strict:
                        raise InputError(err, spec.path)
                    skipped.append({"path": spec.path, "error": err})
                else:
                    records.extend(recs or [])
                bar.update(1)
    finally:
        bar.close()
    if not records:
        raise InputError(f"every file failed; first error: {skipped[0]['error'] if skipped else '?'}", data_root)

    J = len(records[0]["joint_names"])
    layout = FeatureLayout(J)
    for r in records:
        if r["joint_names"] != records[0]["joint_names"] or r["parents"] != records[0]["parents"]:
            raise InputError(f"clip {r['name']} has a different topology than {records[0]['name']}")
    lens = np.array([len(r["x"]) for r in records], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    feats = np.empty((int(lens.sum()), layout.D), dtype=np.float32)
    for r, s, n in zip(records, starts, lens):
        feats[s:s + n] = r["x"]
        r["x"] = None  # free as we go
    split = np.array([r["split"] for r in records])
    skel = np.stack([r["skel"] for r in records]).astype(np.float32)
    train = split == "train"
    if not train.any():
        raise InputError("the build has no training clips (all clips fell into val/test); use a larger --limit")
    rows = np.concatenate([np.arange(s, s + n) for s, n in zip(starts[train], lens[train])])
    kinds = layout.kinds
    fstats = compute_feature_stats(feats, kinds, rows)
    sstats = compute_skeleton_stats(skel[train])

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _write_npz(out / "clips.npz",
               features=feats, clip_start=starts, clip_len=lens, skel_cond=skel, split=split,
               source=np.array([r["source"] for r in records]), character=np.array([r["character"] for r in records]),
               name=np.array([r["name"] for r in records]), group=np.array([r["group"] for r in records]),
               mirrored=np.array([r["mirrored"] for r in records], dtype=bool),
               offsets=np.stack([r["offsets"] for r in records]).astype(np.float32),
               joint_names=np.array(records[0]["joint_names"]), parents=np.array(records[0]["parents"], dtype=np.int64),
               fps=np.array(float(fps)))
    _write_json(out / "prompts.json", [r["prompts"] for r in records])
    _write_npz(out / "stats.npz", mean=fstats["mean"], std=fstats["std"], raw_std=fstats["raw_std"],
               skel_mean=sstats["skel_mean"], skel_std=sstats["skel_std"], kinds=kinds)

    summary = _summary(records, split, lens, fps, window, layout, fstats, sstats, skipped, data_root,
                       holdout_characters, sorted(mirror_sources), limit, sources, time.time() - t0)
    _write_json(out / "summary.json", summary)
    return summary


def _summary(records, split, lens, fps, window, layout, fstats, sstats, skipped, data_root,
             holdout_characters, mirror, limit, sources, seconds) -> dict[str, Any]:
    src = np.array([r["source"] for r in records])
    char = np.array([r["character"] for r in records])
    group = np.array([r["group"] for r in records])
    per_split: dict[str, Any] = {}
    for sp in SPLITS:
        sel = split == sp
        frames = int(lens[sel].sum())
        per_split[sp] = {
            "clips": int(sel.sum()), "frames": frames, "hours": round(frames / fps / 3600.0, 4),
            "characters": sorted(set(char[sel].tolist())),
            "by_source": {s: {"clips": int((sel & (src == s)).sum()), "frames": int(lens[sel & (src == s)].sum()),
                              "motions": len(set(group[sel & (src == s)].tolist()))} for s in sorted(set(src.tolist()))},
            "clips_shorter_than_window": int((sel & (lens < window)).sum()),
        }
    mx = src == "mixamo"
    hold = np.isin(char, list(holdout_characters))
    train_groups = set(group[mx & (split == "train")].tolist())
    test_motion = mx & (split == "test") & ~np.isin(group, list(train_groups))
    mix = {
        "holdout_characters": sorted(holdout_characters),
        "test_motions": sorted(set(group[mx & (split == "test") & ~hold].tolist())),
        "val_motions": sorted(set(group[mx & (split == "val")].tolist())),
        "test_clips_unseen_character_and_motion": int((test_motion & hold).sum()),
        "test_clips_unseen_character_only": int((mx & hold & ~test_motion).sum()),
        "test_clips_unseen_motion_only": int((test_motion & ~hold).sum()),
    }
    try:
        from flowcore.motion.topology import default_skeleton

        default_sk = default_skeleton(TOPOLOGY).to_dict()
    except (FlowreelError, OSError, ValueError, KeyError):
        default_sk = None
    total = int(lens.sum())
    return {
        "format": CACHE_FORMAT, "format_version": CACHE_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "code_version": _git_version(),
        "data_root": str(data_root), "sources": list(sources), "limit": limit, "mirror": mirror,
        "fps": float(fps), "window": int(window),
        "topology": TOPOLOGY, "default_skeleton": default_sk,
        "joint_names": records[0]["joint_names"], "parents": records[0]["parents"],
        "feature_layout": layout.to_dict(),
        "clips": len(records), "frames": total, "hours": round(total / fps / 3600.0, 4),
        "characters": sorted(set(char.tolist())),
        "splits": per_split, "mixamo": mix,
        "bandai_split": {"test_fraction": BANDAI_TEST, "val_fraction": BANDAI_VAL, "unit": "take (content/style/take)"},
        "normalisation": {"std_floors": STD_FLOORS, "std_rel_floor": STD_REL_FLOOR,
                          "floored_channels": fstats["floored"], "contacts": "mean 0.5, std 0.5",
                          "skeleton": {"unique_train_skeletons": int(sstats["n_unique"]), "std_floor_hip_heights": SKEL_STD_FLOOR}},
        "prompts": {"distinct": len({p for r in records for p in r["prompts"]}),
                    "per_clip_mean": round(float(np.mean([len(r["prompts"]) for r in records])), 2)},
        "skipped": skipped, "build_seconds": round(seconds, 1),
    }


# ====================================================================== reading the cache


def _open_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read data cache file ({exc}); rebuild it with `flowreel data build`", path) from exc


def load_stats(cache_dir: str | Path) -> dict[str, np.ndarray]:
    """stats.npz of a cache: mean [D], std [D], skel_mean [12J], skel_std [12J] (float64)."""
    st = _open_npz(Path(cache_dir) / "stats.npz")
    for k in ("mean", "std", "skel_mean", "skel_std"):
        if k not in st:
            raise InputError(f"missing array {k!r}", Path(cache_dir) / "stats.npz")
    return {k: (v.astype(np.float64) if v.dtype.kind == "f" else v) for k, v in st.items()}


AUGMENT_MARGIN = 16  # frames of context on each side of an augmented crop (3 x the facing sigma)


def _summary_topology(cache_dir: Path) -> str:
    try:
        return str(json.loads((cache_dir / "summary.json").read_text(encoding="utf-8"))["topology"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"cannot read the cache's topology for skeleton augmentation: {exc}",
                         cache_dir / "summary.json") from exc


class MotionWindows(torch.utils.data.Dataset):
    """torch Dataset of fixed-length windows from a data cache.

    Item i is a random crop of length `window` from clip `clip_of[i]`; long clips own several
    items (max(1, round(len / window))), so frames are sampled about uniformly. Clips shorter
    than the window are padded at the end with zeros (in normalised units) and mask False.
    Each item is a dict: `x` [W, D] float32 normalised, `mask` [W] bool (True = real frame),
    `skel` [12J] float32 normalised, `prompt` str (one phrasing, drawn at random), `clip` int
    (index into the cache), `start` int (first frame of the crop).

    Randomness is deterministic: the n-th draw of item i uses numpy's generator seeded with
    (seed, i, n), so the same seed and the same access order give the same data, while
    revisiting an item (next epoch) gives a new crop and phrasing.
    `split`: train / val / test / all; `window`: frames (default: the build's --window);
    `sources`: optional subset of {bandai, mixamo}.
    """

    def __init__(self, cache_dir: str | Path, split: str = "train", window: int | None = None, seed: int = 0,
                 sources: Sequence[str] | None = None, stats: Mapping[str, np.ndarray] | None = None,
                 augment: "SkeletonAugment | None" = None, oversample: Mapping[str, float] | None = None):
        root = Path(cache_dir)
        if not (root / "clips.npz").is_file():
            raise InputError("not a data cache (clips.npz missing); build it with `flowreel data build`", root)
        if split not in SPLITS + ("all",):
            raise InputError(f"unknown split {split!r}; expected one of train, val, test, all")
        if window is None:  # the build's --window
            try:
                window = int(json.loads((root / "summary.json").read_text(encoding="utf-8"))["window"])
            except (OSError, ValueError, KeyError, TypeError):
                window = DEFAULT_WINDOW
        if window < 1:
            raise InputError(f"window must be positive, got {window}")
        z = _open_npz(root / "clips.npz")
        st = dict(stats) if stats is not None else load_stats(root)
        try:
            with open(root / "prompts.json", encoding="utf-8") as fh:
                prompts = json.load(fh)
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"cannot read prompts: {exc}", root / "prompts.json") from exc
        sel = np.ones(len(z["clip_len"]), dtype=bool) if split == "all" else (z["split"] == split)
        if sources:
            sel &= np.isin(z["source"], list(sources))
        self.cache_dir = root
        self.split, self.window, self.seed = split, int(window), int(seed)
        self.features = z["features"]
        self.clip_start, self.clip_len = z["clip_start"], z["clip_len"]
        self.clips = np.flatnonzero(sel)
        self.mean = st["mean"].astype(np.float32)
        self.inv_std = (1.0 / st["std"]).astype(np.float32)
        skel = (z["skel_cond"].astype(np.float64) - st["skel_mean"]) / st["skel_std"]
        self.skel = skel.astype(np.float32)
        self.prompts: list[list[str]] = prompts
        self.augment = augment
        self.skel_mean, self.skel_std = st["skel_mean"], st["skel_std"]
        self.offsets, self.fps = z["offsets"], float(z["fps"])
        self._topology = None
        self.source, self.character, self.name = z["source"], z["character"], z["name"]
        reps = np.maximum(1, np.rint(self.clip_len[self.clips] / self.window))
        if oversample:
            unknown = sorted(set(oversample) - set(CORPORA))
            if unknown:
                raise InputError(f"oversample names unknown corpora {unknown}; expected some of {', '.join(CORPORA)}")
            corpus = np.array([clip_corpus(str(self.source[c]), str(self.name[c])) for c in self.clips])
            for name, w in oversample.items():
                reps = np.where(corpus == name, np.maximum(1, np.rint(reps * float(w))), reps)
        reps = reps.astype(np.int64)
        self.clip_of = np.repeat(self.clips, reps)
        self._draws = np.zeros(len(self.clip_of), dtype=np.int64)

    def __len__(self) -> int:
        return len(self.clip_of)

    @property
    def D(self) -> int:
        return int(self.features.shape[1])

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) - self.mean) * self.inv_std).astype(np.float32)

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float32) / self.inv_std + self.mean).astype(np.float32)

    def item(self, i: int, draw: int) -> dict[str, Any]:
        """The `draw`-th version of item i (pure function of seed, i, draw)."""
        if not 0 <= i < len(self.clip_of):
            raise IndexError(f"item {i} out of range for {len(self.clip_of)} windows")
        c = int(self.clip_of[i])
        rng = np.random.default_rng([self.seed, i, draw])
        L, W = int(self.clip_len[c]), self.window
        start = int(rng.integers(0, L - W + 1)) if L > W else 0
        n = min(L, W)
        s0 = int(self.clip_start[c]) + start
        x = np.zeros((W, self.D), dtype=np.float32)
        x[:n] = self.normalize(self.features[s0:s0 + n])
        mask = np.zeros(W, dtype=bool)
        mask[:n] = True
        phr = self.prompts[c]
        prompt = phr[int(rng.integers(len(phr)))] if phr else ""
        skel = self.skel[c].copy()
        if self.augment is not None and self.augment.p > 0:
            arng = np.random.default_rng([self.seed, i, draw, 1])  # own stream: unaugmented draws stay as they were
            if arng.random() < self.augment.p:
                n, feats, skel = self._augmented(c, start, n, arng)
                x[:] = 0.0
                x[:n] = self.normalize(feats)
                mask[:] = False
                mask[:n] = True
        return {"x": torch.from_numpy(x), "mask": torch.from_numpy(mask), "skel": torch.from_numpy(skel),
                "prompt": prompt, "clip": c, "start": start}

    def _augmented(self, c: int, start: int, n: int, rng: np.random.Generator
                   ) -> tuple[int, np.ndarray, np.ndarray]:
        """Frames [start, start+n) of clip c on a random body (flowcore.training.augment): (frames kept, raw
        features [n', D], normalised S [12J]). A margin of AUGMENT_MARGIN frames on each side keeps the
        re-encoding's facing smoothing away from the crop's edges; the clip's last frame is lost to the
        re-encoding's forward differences (n' = n - 1 there)."""
        from flowcore.training.augment import augment_features, random_offsets
        from flowcore.motion.topology import load_topology

        if self._topology is None:
            self._topology = load_topology(_summary_topology(self.cache_dir))
        L, s0 = int(self.clip_len[c]), int(self.clip_start[c])
        a, b = max(0, start - AUGMENT_MARGIN), min(L, start + n + 1 + AUGMENT_MARGIN)
        body = self._topology.skeleton(np.asarray(self.offsets[c], np.float64), name=str(self.character[c]))
        feats, S = augment_features(self.features[s0 + a:s0 + b].astype(np.float64), body,
                                    random_offsets(body, rng, self.augment), self.fps)
        feats = feats[start - a:start - a + n]
        skel = ((S.astype(np.float64) - self.skel_mean) / self.skel_std).astype(np.float32)
        return int(feats.shape[0]), feats, skel

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = int(i)
        if i < 0:
            i += len(self.clip_of)
        d = int(self._draws[i]) if 0 <= i < len(self._draws) else 0
        out = self.item(i, d)
        self._draws[i] += 1
        return out
