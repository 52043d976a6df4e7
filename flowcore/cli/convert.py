"""`flowreel convert`: BVH <-> flowreel motion file (.npz), optionally onto a topology.

    flowreel convert walk.bvh.gz walk.npz --topology flowreel22      # prune/map a Bandai or Mixamo rig
    flowreel convert walk.npz walk.bvh --order ZXY                   # back to BVH (Blender, MotionBuilder)
    flowreel convert in.bvh out.npz --topology-map my_rig.yaml       # your own map file
    flowreel convert mocap_dir/ out_dir/ --topology flowreel22 --to npz --fps 30   # a whole folder
    flowreel convert blender_export.bvh walk.npz --up z              # a Z-up BVH (Blender's default axes)

Without --topology the full rig is kept (fingers and all). The output type follows OUT's suffix
(.npz, .bvh, .bvh.gz); for a folder, --to chooses it. A JSON manifest of what was written goes to
stdout with --json, and to OUT/manifest.json for folders. BVH inputs are checked on the way in: Z-up
data is detected and converted with a warning (--up auto, the default; --up y reads the data as is),
and an implausible character height (< 50 or > 400 cm: metres or millimetres? use --scale) warns.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flowcore.base.atomic import atomic_write_json
from flowcore.cli.common import add_source_options

HELP = "convert BVH <-> flowreel motion files (.npz), optionally pruning/mapping onto a topology"
_IN_SUFFIXES = (".bvh", ".bvh.gz", ".npz")


def _order(value: str) -> str:
    v = value.upper()
    if len(v) != 3 or sorted(v) != ["X", "Y", "Z"]:
        raise argparse.ArgumentTypeError(f"rotation order must be a permutation of XYZ (e.g. ZXY), got {value!r}")
    return v


def _fps(value: str) -> float:
    try:
        f = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"fps must be a number, got {value!r}") from None
    from flowcore.motion.bvh import FPS_RANGE

    lo, hi = FPS_RANGE
    if not (lo <= f <= hi):  # also refuses nan / inf
        raise argparse.ArgumentTypeError(f"fps must be in {lo:g}..{hi:g}, got {value!r}")
    return f


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("convert", help=HELP, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="IN", help="a .bvh, .bvh.gz or .npz file, or a folder of them")
    p.add_argument("output", metavar="OUT", help="output file (.npz, .bvh, .bvh.gz), or a folder when IN is one")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--topology", metavar="NAME",
                   help="map the rig onto this topology (built-in: flowreel22) through the built-in map that "
                        "recognises it (Bandai, Mixamo); without it the full rig is kept")
    g.add_argument("--topology-map", metavar="FILE",
                   help="map the rig with this map YAML (see flowcore/motion/topologies/mixamo.yaml for the keys)")
    p.add_argument("--fps", type=_fps, default=None, metavar="F",
                   help="resample to F frames per second (rotations by slerp, root linearly)")
    p.add_argument("--order", type=_order, default="ZXY", metavar="ORDER",
                   help="rotation channel order of written BVH files (default ZXY)")
    p.add_argument("--to", choices=("npz", "bvh", "bvh.gz"), default="npz",
                   help="output type when converting a folder (default npz)")
    p.add_argument("--json", action="store_true", help="print a JSON manifest instead of the human summary")
    add_source_options(p)
    p.set_defaults(func=run)


def _kind(path: Path) -> str:
    name = path.name.lower()
    for s in (".bvh.gz", ".bvh", ".npz"):
        if name.endswith(s):
            return s
    return path.suffix.lower()


def _convert_one(src: Path, dst: Path, args: argparse.Namespace) -> dict:
    from flowcore.base.errors import InputError
    from flowcore.motion.motion import load_motion, require_frames, save_motion

    if _kind(src) not in _IN_SUFFIXES:
        raise InputError(f"unsupported input type {_kind(src)!r}; expected .bvh, .bvh.gz or .npz", src)
    if _kind(dst) not in _IN_SUFFIXES:
        raise InputError(f"unsupported output type {_kind(dst)!r}; expected .npz, .bvh or .bvh.gz", dst)
    if src.resolve() == dst.resolve():
        raise InputError("output would overwrite the input", dst)
    up = {} if _kind(src) == ".npz" else {"up": args.up}  # a .npz motion is Y-up by format
    motion = require_frames(load_motion(src, topology=args.topology, topology_map=args.topology_map,
                                        scale=args.scale, **up), src)
    if args.fps is not None:
        motion = motion.resampled(args.fps, cover_end=True)  # an explicit rate keeps both ends of the clip
    save_motion(motion, dst, order=args.order)
    return {"input": str(src), "output": str(dst), "frames": motion.n_frames, "fps": motion.fps,
            "joints": motion.skeleton.num_joints, "skeleton": motion.skeleton.name,
            "height_cm": round(motion.skeleton.height(), 3), "rig": motion.meta.get("rig"),
            "topology": motion.meta.get("topology"), "tpose": motion.meta.get("tpose"),
            "warnings": motion.meta.get("warnings", [])}


def run(args: argparse.Namespace) -> int:
    import torch

    from flowcore.base.errors import InputError

    torch.set_num_threads(min(4, torch.get_num_threads()))
    src, dst = Path(args.input), Path(args.output)
    if not src.exists():
        raise InputError("input not found", src)
    if src.is_dir():
        from tqdm import tqdm

        files = sorted(p for p in src.rglob("*") if p.is_file() and _kind(p) in _IN_SUFFIXES)
        if not files:
            raise InputError("folder holds no .bvh, .bvh.gz or .npz files", src)
        if dst.exists() and not dst.is_dir():
            raise InputError("IN is a folder, so OUT must be a folder", dst)
        dst.mkdir(parents=True, exist_ok=True)
        done, failed = [], []
        for f in tqdm(files, desc="convert", unit="file", disable=args.json or not sys.stderr.isatty()):
            rel = f.relative_to(src)
            stem = rel.name[: -len(_kind(f))]
            out = dst / rel.parent / f"{stem}.{args.to}"
            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                done.append(_convert_one(f, out, args))
            except InputError as exc:
                failed.append({"input": str(f), "error": str(exc)})
        manifest = {"command": "convert", "input": str(src), "output": str(dst), "converted": done,
                    "failed": failed}
        atomic_write_json(dst / "manifest.json", manifest)
        if args.json:
            print(json.dumps(manifest, indent=2))
        else:
            print(f"converted {len(done)} of {len(files)} files into {dst} (manifest: {dst / 'manifest.json'})")
            for item in failed:
                print(f"  failed: {item['error']}", file=sys.stderr)
        return 0 if not failed else 2
    item = _convert_one(src, dst, args)
    if args.json:
        print(json.dumps({"command": "convert", **item}, indent=2))
    else:
        print(f"{dst}: {item['frames']} frames at {item['fps']:g} fps, {item['joints']} joints "
              f"({item['skeleton']}, height {item['height_cm']:.1f} cm, rig {item['rig']}, "
              f"topology {item['topology'] or 'full rig'})")
        for w in item["warnings"]:
            print(f"  warning: {w}", file=sys.stderr)
    return 0
