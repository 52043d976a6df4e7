"""Options and output handling shared by the model commands (generate, edit, retarget)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any, Iterator
from contextlib import contextmanager


#: --heading on `flowreel generate`, `eval generation` and `eval judge` (flowcore.base.defaults.HEADINGS)
HEADING_HELP = ("where a generated motion takes its facing from: gen (x_gen's integrated root yaw velocity, where "
                "this model puts turns) or ret (x_ret's root row, the paper's; never drifts, but this model's turns "
                "do not show there; docs/RESULTS.md, \"Turns\")")

def add_model_options(p: argparse.ArgumentParser, defaults: Any = None) -> None:
    """--checkpoint/--steps/--seed/--postprocess/--out/--order. `defaults`: flowcore.base.defaults.GENERATE,
    EDIT or RETARGET, the values job files use too (steps, seed, postprocess)."""
    from flowcore.base import defaults as D

    d = defaults if defaults is not None else D.GENERATE
    g = p.add_argument_group("model and sampling")
    g.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped default model)")
    g.add_argument("--steps", type=int, default=d.steps, help=f"integration steps, >= 1 (default {d.steps}: chosen by measurement, "
                   "docs/RESULTS.md 'Speed'; the paper uses 100)")
    g.add_argument("--seed", type=seed_value, default=d.seed,
                   help=f"random seed (default {d.seed}; same seed = bit-identical output on a machine)")
    g.add_argument("--postprocess", action=argparse.BooleanOptionalAction, default=d.postprocess,
                   help="foot locking + leg IK + smoothing (default: " + ("on" if d.postprocess else "off") + ")")
    g.add_argument("--out", default=None, help="output folder (motion.npz, motion.bvh, manifest.json); default "
                   "out/<command>-<source or prompt>")
    g.add_argument("--order", type=rotation_order, default="ZXY",
                   help="rotation order of the written BVH (default ZXY)")
    g.add_argument("--threads", type=int, default=D.THREADS,
                   help=f"torch threads (default {D.THREADS}: faster than one per core on a shared machine)")
    g.add_argument("--render", action="store_true",
                   help="also write video.mp4 and poster.png beside the motion (512x512, captioned with the "
                        "prompt; the job keys' defaults, see docs/JOBS.md) and print how to view them")


DATA_ROOT_HELP = "folder for ${data_root} in the job (default: $FLOWREEL_DATA_ROOT or ../shared/data)"


def add_root_options(p: argparse.ArgumentParser, out_help: str = "output root") -> None:
    """--out-root and --data-root, as every command that reads a job file takes them."""
    from flowcore.base.defaults import OUT_ROOT

    p.add_argument("--out-root", type=Path, default=Path(OUT_ROOT), help=f"{out_help} (default: {OUT_ROOT})")
    p.add_argument("--data-root", type=Path, default=None, help=DATA_ROOT_HELP)


def set_threads(n: int | None) -> None:
    """torch's intra-op thread count for this process (flowcore.base.defaults.THREADS unless given).
    Where torch is not imported yet it is not imported here (1.8 s: most of a Slurm member's start
    for stages that never load the model): OMP_NUM_THREADS, which torch reads when it starts, says
    the same to this process and to the workers it starts."""
    import os
    import sys

    from flowcore.base.defaults import THREADS

    k = int(n or THREADS)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(k)
    else:
        os.environ["OMP_NUM_THREADS"] = str(k)


def seed_value(value: str) -> int:
    """argparse type of --seed: an integer 0..MAX_SEED (what the torch generator can take)."""
    from flowcore.base.defaults import MAX_SEED

    try:
        v = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be a whole number 0..{MAX_SEED}, got {value[:40]!r}") from None
    if not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"seed must be in 0..{MAX_SEED} (2^62), got {value[:40]}")
    return v


def rotation_order(value: str) -> str:
    """argparse type of --order: a permutation of XYZ (e.g. ZXY)."""
    v = value.upper()
    if len(v) != 3 or sorted(v) != ["X", "Y", "Z"]:
        raise argparse.ArgumentTypeError(f"rotation order must be a permutation of XYZ (e.g. ZXY), got {value[:40]!r}")
    return v


def add_crop_options(p: argparse.ArgumentParser) -> None:
    """--start/--seconds: the part of the source clip to use (Motion.cropped), as the job keys."""
    g = p.add_argument_group("source crop")
    g.add_argument("--start", type=float, default=0.0, metavar="SECONDS",
                   help="start this many seconds into the source (default 0)")
    g.add_argument("--seconds", type=float, default=None, metavar="SECONDS",
                   help="use this many seconds of the source (default: to the end)")


def _scale(value: str) -> float:
    try:
        f = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"scale must be a number, got {value!r}") from None
    if not (0 < f < 1e6):
        raise argparse.ArgumentTypeError(f"scale must be a positive number, got {value!r}")
    return f


def add_source_options(p: argparse.ArgumentParser) -> None:
    """`--up {auto,y,z}` and `--scale F` for commands that read BVH files (flowcore.motion.upaxis)."""
    g = p.add_argument_group("BVH input")
    g.add_argument("--up", choices=("auto", "y", "z"), default="auto",
                   help="up axis of BVH inputs: auto (default: Z-up data, e.g. Blender's default export, is "
                        "detected and converted with a warning), y (read as is), z (convert Z-up to Y-up)")
    g.add_argument("--scale", type=_scale, default=1.0, metavar="F",
                   help="multiply BVH lengths by F (100 for a file in metres, 0.1 for millimetres; default 1)")


def load_source(path: str, what: str = "--source", start: float = 0.0, seconds: float | None = None,
                up: str = "auto", scale: float = 1.0):
    """A BVH (mapped onto the canonical topology; `up` / `scale` as in flowcore.motion.loading.load_motion) or
    a flowreel .npz motion file, cropped to [start, start + seconds) seconds when a crop is given
    (errors name the option and the clip length)."""
    from flowcore.base.errors import InputError
    from flowcore.motion.motion import require_frames
    from flowcore.motion.loading import load_motion

    p = Path(path)
    if not p.exists():
        raise InputError(f"{what}: no such file", p)
    if not p.is_file():
        raise InputError(f"{what}: {'a folder' if p.is_dir() else 'not a regular file'}; expected a .bvh, "
                         ".bvh.gz or .npz file", p)
    topo = None if p.suffix == ".npz" else "flowreel22"
    m = load_motion(p, scale=scale) if topo is None else load_motion(p, topology=topo, up=up, scale=scale)
    require_frames(m, p)
    if not start and seconds is None:
        return m
    try:
        return m.cropped(start, seconds)
    except InputError as exc:
        opts = f"--start {start:g}" + ("" if seconds is None else f" --seconds {seconds:g}")
        raise InputError(f"{opts}: {exc}") from None


def check_number(name: str, value: float | int | None, lo: float | None = None, hi: float | None = None,
                 hi_open: bool = False, lo_open: bool = False) -> None:
    """Raise InputError naming option `name` unless lo <= value <= hi (or < with *_open); None passes.
    Commands call this before loading the model, so a typo costs no model load."""
    from flowcore.base.errors import InputError

    if value is None:
        return
    if not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value}")
    bad = ((lo is not None and (value <= lo if lo_open else value < lo))
           or (hi is not None and (value >= hi if hi_open else value > hi)))
    if bad:
        lo_txt = "" if lo is None else f"{lo:g} {'<' if lo_open else '<='} "
        hi_txt = "" if hi is None else f" {'<' if hi_open else '<='} {hi:g}"
        raise InputError(f"{name} must satisfy {lo_txt}{name}{hi_txt}, got {value:g}")


def check_out(out: str | None) -> None:
    """--out must be a folder or not exist yet (checked before any model loads)."""
    from flowcore.base.errors import InputError

    if out is None:
        return
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise InputError("--out names an existing file; expected a folder (new or existing)", p)
    parent = next((a for a in p.absolute().parents if a.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InputError(f"--out: {parent} is a file, so no folder can be made under it", p)


def check_model_options(args: argparse.Namespace) -> None:
    """Ranges of the options every model command has (and edit/retarget's transport options when
    present; the job schema enforces the same ranges) and that --checkpoint names a checkpoint."""
    check_number("--steps", args.steps, lo=1, hi=10_000)
    check_number("--threads", getattr(args, "threads", 1), lo=1, hi=256)
    check_out(getattr(args, "out", None))
    if getattr(args, "checkpoint", None) is not None:
        from flowcore.model.checkpoint import resolve_checkpoint_dir

        resolve_checkpoint_dir(args.checkpoint)  # InputError naming the path; reads no weights
    for opt in ("tau_min", "n_avg", "tail_steps", "w_skel", "w_text", "w_src_text", "w_tgt_text"):
        if not hasattr(args, opt):
            continue
        name, v = "--" + opt.replace("_", "-"), getattr(args, opt)
        if opt == "tau_min":
            check_number(name, v, lo=0.0, hi=1.0, hi_open=True)
        elif opt == "n_avg":
            check_number(name, v, lo=1, hi=64)
        elif opt == "tail_steps":
            check_number(name, v, lo=0, hi=args.steps)
        else:
            check_number(name, v, lo=0.0, hi=50.0)


@contextmanager
def progress_bar(desc: str) -> Iterator[Any]:
    """A tqdm bar driven by `progress(step, steps)` callbacks."""
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit="step", leave=False, dynamic_ncols=True)

    def update(i: int, n: int) -> None:
        if bar.total != n:
            bar.reset(total=n)
        bar.n = i
        bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def default_out(command: str, name: str) -> str:
    """out/<command>-<name> with the name reduced to a safe file name (a source's stem or a prompt)."""
    import re

    stem = Path(name).name
    for suf in (".gz", ".bvh", ".npz"):
        stem = stem[: -len(suf)] if stem.endswith(suf) else stem
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", stem).strip("-.")[:60] or "motion"
    from flowcore.base.defaults import OUT_ROOT

    return str(Path(OUT_ROOT) / f"{command}-{safe}")


def write_outputs(motions: list, out: str, order: str, render: bool = False) -> list[dict]:
    """Save each motion as .npz + .bvh in `out` and a manifest.json listing them; with `render`,
    also a video and poster of each (see render_outputs)."""
    from flowcore.base.atomic import atomic_write_json
    from flowcore.motion.motion import save_motion

    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, m in enumerate(motions):
        stem = "motion" if len(motions) == 1 else f"motion_{i:03d}"
        save_motion(m, d / f"{stem}.npz")
        save_motion(m, d / f"{stem}.bvh", order=order)
        rows.append({"npz": f"{stem}.npz", "bvh": f"{stem}.bvh", "frames": m.n_frames, "fps": m.fps, "meta": m.meta})
    if render:
        render_outputs(d, rows, motions)
    atomic_write_json(d / "manifest.json", {"outputs": rows})
    for r in rows:
        print(d / r["npz"])
    if render:
        for r in rows:
            print(d / r["video"])
        first = (d / rows[0]["video"]).absolute()
        print(f"view: xdg-open {first}   (or open file://{first} in a browser; poster: {rows[0]['poster']})")
    return rows


def render_outputs(d: Path, rows: list[dict], motions: list) -> None:
    """Render each saved motion (rows from write_outputs) to <stem>.mp4 + poster beside it: video.mp4
    and poster.png for a single motion. The settings are a job's `defaults.render` (the prompt as
    caption, no label); adds "video"/"poster" to each row. Render failures (no off-screen OpenGL, no
    encoder) are an OutputError naming the saved motion."""
    from flowcore.base.errors import OutputError
    from flowcore.batch.jobs import OKABE_ITO, RenderSpec
    from flowcore.batch.rendering import render_task

    spec = RenderSpec().model_dump()
    spec.pop("colors", None)
    spec["color"] = OKABE_ITO[0]
    for r, m in zip(rows, motions):
        stem = r["npz"][: -len(".npz")]
        video = d / ("video.mp4" if stem == "motion" else f"{stem}.mp4")
        poster = d / ("poster.png" if stem == "motion" else f"{stem}.poster.png")
        prompt = (m.meta or {}).get("prompt") if isinstance(getattr(m, "meta", None), dict) else None
        req = {"motion": str(d / r["npz"]), "video": str(video), "poster": str(poster), "filmstrip": None,
               "filmstrip_frames": 0, "render": spec, "label": "", "caption": prompt or None}
        try:
            render_task(req)
        except Exception as exc:  # noqa: BLE001 - the motion is saved; say why there is no video
            raise OutputError(f"the motion is saved ({d / r['npz']}) but rendering it failed: {exc}", video) from exc
        r["video"], r["poster"] = video.name, poster.name
