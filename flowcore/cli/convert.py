"""`flowreel convert`: any motion format in (flowcore.motion.formats, docs/FORMATS.md), BVH, flowreel
.npz, HumanML3D joints / 263-dim features .npy (and the other registered writers) out.

    flowreel convert walk.bvh.gz walk.npz --topology flowreel22      # prune/map a Bandai or Mixamo rig
    flowreel convert walk.npz walk.bvh --order ZXY                   # back to BVH (Blender, MotionBuilder)
    flowreel convert in.bvh out.npz --topology-map my_rig.yaml       # your own map file
    flowreel convert mocap_dir/ out_dir/ --topology flowreel22 --to npz --fps 30   # a whole folder
    flowreel convert blender_export.bvh walk.npz --up z              # a Z-up BVH (Blender's default axes)
    flowreel convert new_joints/012314.npy walk.bvh --units m        # HumanML3D joints -> BVH in metres
    flowreel convert walk.bvh feats.npy --out-format humanml3d-263   # 263-dim features for an evaluator
    flowreel convert results.npy mdm_bvh/ --to bvh                   # MDM: one file per sample
    flowreel convert walk.bvh walk.glb                               # glTF 2.0 binary: skinned skeleton + animation

Without --topology the full rig is kept (fingers and all). The output type follows OUT's suffix
(.npz, .bvh, .bvh.gz, .glb, .npy = HumanML3D joints; --out-format picks another writer of that suffix); for a
folder, or an input holding several motions (MDM results.npy), --to chooses it. Inputs are detected
from content (--format to force; a guess from an array's shape warns). A JSON manifest of what was written goes to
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

HELP = "convert motion files: BVH, flowreel .npz, HumanML3D joints / 263 features, KIT, MDM results.npy, ..."


def _readable() -> tuple[str, ...]:
    from flowcore.motion.formats import formats

    return tuple(sorted({s for f in formats().values() if f.read for s in f.suffixes}, key=len, reverse=True))


def _writable() -> tuple[str, ...]:
    from flowcore.motion.formats import formats

    return tuple(sorted({s for f in formats().values() if f.write for s in f.suffixes}, key=len, reverse=True))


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
    p.add_argument("input", metavar="IN", help="a motion file (docs/FORMATS.md), or a folder of them")
    p.add_argument("output", metavar="OUT", help="output file (.npz, .bvh, .bvh.gz, .npy, ...), or a folder")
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
    p.add_argument("--to", default="npz", metavar="SUFFIX",
                   help="output type for a folder or a multi-motion input: npz (default), bvh, bvh.gz, npy, ...")
    p.add_argument("--format", default="auto", metavar="NAME",
                   help="input format (default auto: detected from content; docs/FORMATS.md lists the names)")
    p.add_argument("--out-format", default="auto", metavar="NAME",
                   help="output format (default: by suffix; .npy = humanml3d joints, humanml3d-263 for features)")
    p.add_argument("--in-fps", type=_fps, default=None, metavar="F",
                   help="the input's frame rate where the format has none or it is wrong (HumanML3D 20, KIT 12.5)")
    p.add_argument("--units", choices=("cm", "m"), default="cm", help="length unit of written BVH files")
    p.add_argument("--mean", metavar="FILE", help="263 features: the model's mean.npy (undo / apply normalisation)")
    p.add_argument("--std", metavar="FILE", help="263 features: the model's std.npy")
    p.add_argument("--body-model", metavar="DIR", default=None,
                   help="SMPL-family model folder for SMPL/AMASS .npz inputs (or FLOWREEL_BODY_MODELS)")
    p.add_argument("--json", action="store_true", help="print a JSON manifest instead of the human summary")
    add_source_options(p)
    p.set_defaults(func=run)


def _kind(path: Path) -> str:
    name = path.name.lower()
    for s in _readable() + _writable():
        if name.endswith(s):
            return s
    return path.suffix.lower()


def _read(src: Path, args: argparse.Namespace) -> list:
    """The motions of `src` (flowcore.motion.formats.Loaded), with the CLI's reading options."""
    from flowcore.base.errors import InputError
    from flowcore.motion.formats import read_motions
    from flowcore.motion.formats.load import read_options
    from flowcore.motion.motion import require_frames
    from flowcore.motion.loading import load_motion

    if args.format == "auto" and _kind(src) not in _readable():
        raise InputError(f"unsupported input type {_kind(src)!r}; expected one of {', '.join(_readable())}", src)
    if args.format == "auto" and _kind(src) in (".bvh", ".bvh.gz", ".npz") and args.in_fps is None \
            and args.body_model is None:
        up = {} if _kind(src) == ".npz" else {"up": args.up}  # a .npz motion is Y-up by format
        from flowcore.motion.formats import Loaded

        if _kind(src) != ".npz" or _is_flowreel_npz(src):
            return [Loaded(require_frames(load_motion(src, topology=args.topology, topology_map=args.topology_map,
                                                      scale=args.scale, **up), src))]
    opt = read_options(fps=args.in_fps, up=args.up, scale=None if args.scale == 1.0 else args.scale,
                       body_model=args.body_model, mean=args.mean, std=args.std, topology=args.topology,
                       topology_map=args.topology_map)
    items = read_motions(src, args.format, opt)
    for it in items:
        require_frames(it.motion, src)
    return items


def _is_flowreel_npz(path: Path) -> bool:
    from flowcore.motion.formats.registry import probe
    from flowcore.motion.formats.native import _sniff_npz

    try:
        return _sniff_npz(probe(path)) is not None
    except Exception:  # noqa: BLE001 - unreadable: let load_motion say why
        return True


def _write(motion, dst: Path, args: argparse.Namespace) -> dict:
    from flowcore.motion.formats import write_motion

    opts = {"order": args.order, "units": args.units, "fps": args.fps, "mean": args.mean, "std": args.std}
    return write_motion(motion, dst, format=args.out_format, **opts)


def _convert_one(src: Path, dst: Path, args: argparse.Namespace) -> dict:
    from flowcore.base.errors import InputError

    if src.resolve() == dst.resolve():
        raise InputError("output would overwrite the input", dst)
    items = _read(src, args)
    if len(items) > 1:
        return _convert_members(src, dst, items, args)
    if args.out_format == "auto" and _kind(dst) not in _writable():
        raise InputError(f"unsupported output type {_kind(dst)!r}; expected one of {', '.join(_writable())}", dst)
    return _write_item(src, dst, items[0], args)


def _write_item(src: Path, dst: Path, item, args: argparse.Namespace) -> dict:
    motion = item.motion
    if args.fps is not None:
        motion = motion.resampled(args.fps, cover_end=True)  # an explicit rate keeps both ends of the clip
    info = _write(motion, dst, args)
    return {"input": str(src), "output": str(dst), "frames": info.get("frames", motion.n_frames),
            "fps": info.get("fps", motion.fps), "format": info.get("format"), "member": item.name or None,
            "prompt": item.prompt, "fit_error_mm": item.fit,
            "joints": motion.skeleton.num_joints, "skeleton": motion.skeleton.name,
            "height_cm": round(motion.skeleton.height(), 3), "rig": motion.meta.get("rig"),
            "topology": motion.meta.get("topology"), "tpose": motion.meta.get("tpose"),
            "warnings": motion.meta.get("warnings", [])}


def _convert_members(src: Path, dst: Path, items: list, args: argparse.Namespace) -> dict:
    """A multi-motion input (MDM results.npy): OUT is a folder, one `<member>.<--to>` per motion."""
    from flowcore.base.errors import InputError

    if dst.exists() and not dst.is_dir():
        raise InputError(f"holds {len(items)} motions, so OUT must be a folder", dst)
    dst.mkdir(parents=True, exist_ok=True)
    done = [_write_item(src, dst / f"{it.name}.{args.to.lstrip('.')}", it, args) for it in items]
    return {"input": str(src), "output": str(dst), "members": done, "frames": sum(d["frames"] for d in done),
            "fps": done[0]["fps"], "joints": done[0]["joints"], "skeleton": done[0]["skeleton"],
            "height_cm": done[0]["height_cm"], "rig": None, "topology": None, "warnings": []}


def run(args: argparse.Namespace) -> int:
    import torch

    from flowcore.base.errors import InputError

    torch.set_num_threads(min(4, torch.get_num_threads()))
    src, dst = Path(args.input), Path(args.output)
    if not src.exists():
        raise InputError("input not found", src)
    if src.is_dir():
        from tqdm import tqdm

        files = sorted(p for p in src.rglob("*") if p.is_file() and _kind(p) in _readable())
        if not files:
            raise InputError(f"folder holds no motion files ({', '.join(_readable())})", src)
        if dst.exists() and not dst.is_dir():
            raise InputError("IN is a folder, so OUT must be a folder", dst)
        dst.mkdir(parents=True, exist_ok=True)
        done, failed = [], []
        for f in tqdm(files, desc="convert", unit="file", disable=args.json or not sys.stderr.isatty()):
            rel = f.relative_to(src)
            stem = rel.name[: -len(_kind(f))]
            out = dst / rel.parent / f"{stem}.{args.to.lstrip('.')}"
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
    elif "members" in item:
        print(f"{dst}: {len(item['members'])} motions written ({', '.join(m['output'] for m in item['members'][:4])}"
              f"{', ...' if len(item['members']) > 4 else ''})")
    else:
        print(f"{dst}: {item['frames']} frames at {item['fps']:g} fps, {item['joints']} joints "
              f"({item['skeleton']}, height {item['height_cm']:.1f} cm, rig {item['rig']}, "
              f"topology {item['topology'] or 'full rig'})")
        for w in item["warnings"]:
            print(f"  warning: {w}", file=sys.stderr)
    return 0
