"""`flowreel render`: motions (any format of docs/FORMATS.md: BVH, flowreel .npz, HumanML3D / KIT /
263-feature .npy, MDM results.npy, ...) to browser-playable videos and stills.

    flowreel render walk.bvh.gz --out out/                       # out/walk.mp4 (H.264, 512x512, shadows)
    flowreel render a.npz b.npz --layout grid --labels GT,ours --out cmp.mp4
    flowreel render gen.npz ref.npz --layout overlay --ghost --out overlay.mp4
    flowreel render walk.bvh --style mannequin --camera orbit --size 1024 --out walk.webm
    flowreel render walk.bvh --filmstrip --poster --thumbnail --out figs/   # + PNG/PDF filmstrip, poster, GIF
    flowreel render out/generate-a-person-walks/motion.npz --out walk.mp4  # captioned with the stored prompt
    flowreel render new_joints/012314.npy --out walk.mp4                # HumanML3D joints (rotations fitted)
    flowreel render results.npy --out mdm/                              # MDM: one video per sample, captioned
    flowreel render results.npy --layout grid --out mdm_grid.mp4        # all samples in one grid

The caption is --caption, else the prompt stored in a .npz motion (meta "prompt"; --no-caption: none);
labels are --labels, else the file stems (the folder's name for a generic motion.npz).
--out is a file (.mp4, .webm, .gif, .webp, .png = poster/grid still) or a folder (one video per
motion, or one for --layout side-by-side|overlay|grid). A JSON manifest (render.json in the folder,
or OUT.json beside a file) lists what was written, the settings and timings.
Exit codes: 0 ok, 2 unusable input or option, 3 no off-screen OpenGL (the message names the Debian
packages to install), 4 video encoder failure.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

HELP = "render motions (.npz / BVH) to MP4/WebM videos, posters, GIFs and filmstrips (headless EGL/OSMesa)"
VIDEO_SUFFIXES = (".mp4", ".webm")
STILL_SUFFIXES = (".gif", ".webp", ".png")
EXIT_NO_GL, EXIT_ENCODER = 3, 4


def parse_size(text: str) -> tuple[int, int]:
    """'512' or '640x360' -> (width, height)."""
    t = text.lower().strip()
    try:
        if "x" in t:
            w, h = (int(v) for v in t.split("x", 1))
        else:
            w = h = int(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be N or WxH in pixels, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def parse_range(text: str) -> tuple[int, int]:
    """'START:STOP' (source frames, STOP exclusive; either may be empty)."""
    try:
        a, b = text.split(":", 1)
        start = int(a) if a.strip() else 0
        stop = int(b) if b.strip() else 10**9
    except ValueError:
        raise argparse.ArgumentTypeError(f"frame range must be START:STOP, got {text!r}") from None
    if start < 0 or stop <= start:
        raise argparse.ArgumentTypeError(f"frame range needs 0 <= START < STOP, got {text!r}")
    return start, stop


def _positive(kind: type, name: str):
    def conv(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"{name} must be positive, got {text!r}")
        return v
    return conv


def add_render_options(p: argparse.ArgumentParser) -> None:
    """Options shared by `render` and `check-render` (what the picture looks like)."""
    g = p.add_argument_group("picture")
    g.add_argument("--size", type=parse_size, default=None, metavar="N|WxH",
                   help="frame size in pixels (default 512; capped at 4096, odd sizes rounded up to even)")
    g.add_argument("--camera", choices=("follow", "fixed", "orbit"), default=None, help="camera (default follow)")
    g.add_argument("--projection", choices=("perspective", "orthographic"), default=None)
    g.add_argument("--azimuth", type=float, default=None, metavar="DEG",
                   help="camera azimuth around +Y; 0 = in front of a +Z-facing character (default 30)")
    g.add_argument("--elevation", type=float, default=None, metavar="DEG", help="camera elevation (default 15)")
    g.add_argument("--distance", type=_positive(float, "--distance"), default=None, metavar="CM",
                   help="camera distance (default: auto-framing)")
    g.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=None, help="shadow mapping (default on)")
    g.add_argument("--floor", action=argparse.BooleanOptionalAction, default=None, help="checker floor (default on)")
    g.add_argument("--trail", action=argparse.BooleanOptionalAction, default=None, help="root trail (default on)")
    g.add_argument("--contacts", action=argparse.BooleanOptionalAction, default=None,
                   help="foot-contact markers (default on)")
    g.add_argument("--fog", action="store_true", default=None, help="distance fog")
    g.add_argument("--aa", choices=("msaa", "ssaa", "none"), default=None, help="anti-aliasing (default msaa)")
    g.add_argument("--style", choices=("stick", "mannequin"), default="stick",
                   help="stick figure or smooth mannequin body (default stick)")
    g.add_argument("--mesh", metavar="FILE", default=None,
                   help="a mesh (OBJ/GLB/PLY) in the skeleton's T-pose, skinned to the motion")
    g.add_argument("--mesh-mode", choices=("lbs", "rigid"), default="lbs",
                   help="mesh binding: linear blend skinning with automatic weights, or rigid per bone")
    g.add_argument("--mesh-fit", choices=("bbox", "none"), default="bbox",
                   help="scale/move the mesh onto the skeleton's bounding box (default) or use it as is")
    g.add_argument("--colors", default=None, metavar="C1,C2,..",
                   help="per-motion colours: '#rrggbb' or names separated by commas")
    g.add_argument("--background", default=None, metavar="COLOR", help="background colour")
    g.add_argument("--backend", choices=("auto", "gl", "raster"), default=None,
                   help="who draws: raster (numpy + OpenCV, no GL; stick and mannequin), gl, or auto (default: "
                        "raster where GL is a CPU rasteriser such as llvmpipe, else GL; meshes always GL)")
    g.add_argument("--platform", choices=("auto", "egl", "osmesa"), default="auto",
                   help="off-screen OpenGL platform (default auto: EGL, else OSMesa)")
    g.add_argument("--topology", default=None, metavar="NAME",
                   help="map BVH rigs onto this topology first (e.g. flowreel22); default: the full rig")
    g.add_argument("--topology-map", default=None, metavar="FILE", help="map BVH rigs with this map YAML")
    g.add_argument("--mesh-up", choices=("auto", "y", "z"), default="auto",
                   help="up axis of the --mesh file: auto (default: a mesh much taller along Z than along Y "
                        "is taken as Z-up and rotated upright, with a warning), y (as is), z (rotate Z-up to Y-up)")
    from flowcore.cli.common import add_source_options

    add_source_options(p)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("render", help=HELP, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("motions", nargs="+", metavar="MOTION",
                   help="motion files: .bvh/.bvh.gz, flowreel .npz, HumanML3D/KIT/263 .npy, MDM results.npy, ...")
    p.add_argument("--out", required=True, help="output file (.mp4/.webm/.gif/.webp/.png) or folder")
    add_render_options(p)
    add_format_options(p)
    t = p.add_argument_group("time")
    t.add_argument("--fps", type=_positive(float, "--fps"), default=None, help="output fps (default: the motion's)")
    t.add_argument("--speed", type=_positive(float, "--speed"), default=1.0, help="playback speed (default 1)")
    t.add_argument("--frames", type=parse_range, default=None, metavar="START:STOP",
                   help="source frame range (STOP exclusive)")
    m = p.add_argument_group("several motions")
    m.add_argument("--layout", choices=("separate", "side-by-side", "overlay", "grid"), default="separate",
                   help="one video per motion (default), side by side or overlaid in one scene, or a grid of cells")
    m.add_argument("--ghost", action="store_true", help="with --layout overlay: draw all but the first as ghosts")
    m.add_argument("--time-shift", action="store_true", help="shift in-place motions sideways over time (paper figures)")
    m.add_argument("--labels", default=None, metavar="A,B,..", help="labels (default: file names)")
    m.add_argument("--columns", type=int, default=None, help="grid columns")
    o = p.add_argument_group("outputs")
    o.add_argument("--caption", default=None,
                   help="caption text (default: the prompt stored in a .npz motion, if any)")
    o.add_argument("--no-caption", action="store_true", help="no caption (not even the stored prompt)")
    o.add_argument("--no-counter", action="store_true", help="no frame counter")
    o.add_argument("--codec", choices=("h264", "vp9"), default=None, help="video codec for folder outputs (default h264)")
    o.add_argument("--crf", type=int, default=None, help="encoder quality (default 20 H.264 / 34 VP9)")
    o.add_argument("--preset", default=None,
                   help="x264 preset (default: the renderer's, renderer.settings.H264_PRESET; docs/RENDERING.md 'Speed')")
    o.add_argument("--poster", action="store_true", help="also write a PNG poster frame")
    o.add_argument("--poster-frame", default="middle", metavar="first|middle|N",
                   help="the poster's frame: first, middle (default) or an output frame index")
    o.add_argument("--thumbnail", nargs="?", const="gif", choices=("gif", "webp"), default=None,
                   help="also write an animated thumbnail: gif (default when no value is given) or webp")
    o.add_argument("--filmstrip", action="store_true", help="also write filmstrip stills (PNG + PDF)")
    o.add_argument("--poses", type=int, default=7, help="poses per filmstrip (default 7)")
    o.add_argument("--png-frames", action="store_true", help="write a PNG frame sequence instead of a video")
    o.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def add_format_options(p: argparse.ArgumentParser) -> None:
    """How to read non-BVH inputs (flowcore.motion.formats; docs/FORMATS.md)."""
    g = p.add_argument_group("motion formats")
    g.add_argument("--format", default="auto", metavar="NAME",
                   help="input format (default auto: detected from content; a guess from an array's shape warns)")
    g.add_argument("--in-fps", type=_positive(float, "--in-fps"), default=None, metavar="F",
                   help="the input's frame rate where the format has none (HumanML3D 20, KIT 12.5)")
    g.add_argument("--mean", metavar="FILE", help="263 features: the model's mean.npy (undo its normalisation)")
    g.add_argument("--std", metavar="FILE", help="263 features: the model's std.npy")
    g.add_argument("--body-model", metavar="DIR", default=None, help="SMPL-family model folder (SMPL/AMASS .npz)")


def load_inputs(args: argparse.Namespace) -> list[tuple[Any, str, str]]:
    """(motion, output stem, default label) for every motion of every input: one per file, one per
    member of a multi-motion file (MDM results.npy: stem `results_sample00_rep00`, label the member)."""
    out: list[tuple[Any, str, str]] = []
    for path in args.motions:
        for m, member in _read_all(path, args):
            stem = _stem(path) + (f"_{member}" if member else "")
            out.append((m, stem, member or default_label(path)))
    return out


def _read_all(path: str, args: argparse.Namespace) -> list[tuple[Any, str]]:
    from flowcore.base.errors import FlowreelError, InputError
    from flowcore.motion.formats import read_motions
    from flowcore.motion.formats.load import read_options
    from flowcore.motion.motion import require_frames

    fmt = getattr(args, "format", "auto")
    extra = [getattr(args, k, None) for k in ("in_fps", "mean", "std", "body_model")]
    low = path.lower()
    if fmt == "auto" and not any(extra) and (low.endswith((".bvh", ".bvh.gz")) or _flowreel_npz(path)):
        return [(load_motion_checked(path, args.topology, args.topology_map, args.up, args.scale), "")]
    p = Path(path)
    if not p.exists():
        raise InputError("no such motion file", p)
    if not p.is_file():
        raise InputError("not a file (expected a motion file)", p)
    in_fps, mean, std, body_model = extra
    opt = read_options(fps=in_fps, up=args.up, scale=None if args.scale == 1.0 else args.scale, mean=mean, std=std,
                       body_model=body_model, topology=args.topology, topology_map=args.topology_map)
    try:
        return [(require_frames(it.motion, p), it.name) for it in read_motions(p, fmt, opt)]
    except FlowreelError:
        raise
    except (ValueError, KeyError, OSError, EOFError) as exc:
        raise InputError(f"cannot read motion: {exc}", p) from exc


def _flowreel_npz(path: str) -> bool:
    """A .npz that is flowreel's own motion file (or unreadable: load_motion_checked says why)."""
    if not path.lower().endswith(".npz"):
        return False
    from flowcore.motion.formats.native import _sniff_npz
    from flowcore.motion.formats.registry import probe

    try:
        return _sniff_npz(probe(Path(path))) is not None
    except Exception:  # noqa: BLE001
        return True


# -- motion -> renderer.Character ---------------------------------------------------------------------
def load_motion_checked(path: str, topology: str | None = None, topology_map: str | None = None,
                        up: str = "auto", scale: float = 1.0) -> Any:
    """flowcore.motion.loading.load_motion with file checks and every read failure as InputError."""
    from flowcore.base.errors import FlowreelError, InputError
    from flowcore.motion.motion import require_frames
    from flowcore.motion.loading import load_motion

    p = Path(path)
    if not p.exists():
        raise InputError("no such motion file", p)
    if not p.is_file():
        raise InputError("not a file (expected a .npz, .bvh or .bvh.gz motion)", p)
    try:
        return require_frames(load_motion(p, topology=topology, topology_map=topology_map,
                                          **_bvh_options(p, up, scale)), p)
    except FlowreelError:
        raise
    except (ValueError, KeyError, OSError, EOFError) as exc:
        raise InputError(f"cannot read motion: {exc}", p) from exc


def _bvh_options(path: Path, up: str, scale: float) -> dict:
    """--up applies to BVH inputs only (a .npz motion is Y-up by format); --scale to BVH (an error for .npz)."""
    return {"scale": scale} if path.name.lower().endswith(".npz") else {"up": up, "scale": scale}


def stored_prompt(motion: Any) -> str | None:
    """The prompt a flowreel .npz motion was made from (meta "prompt"), else None."""
    meta = getattr(motion, "meta", None) or {}
    p = meta.get("prompt") if isinstance(meta, dict) else None
    return p.strip() if isinstance(p, str) and p.strip() else None


def default_label(path: str) -> str:
    """A motion's label: its file stem, with the folder's name for the generic names the model
    commands write (motion.npz -> 'generate-a-person-walks', motion_001.npz -> '... motion_001')."""
    stem = _stem(path)
    parent = Path(path).absolute().parent.name
    if parent and stem == "motion":
        return parent
    if parent and stem.startswith("motion_") and stem[7:].isdigit():
        return f"{parent} {stem}"
    return stem


def _stem(path: str) -> str:
    name = Path(path).name
    for s in (".bvh.gz", ".bvh", ".npz"):
        if name.lower().endswith(s):
            return name[: -len(s)]
    return Path(path).stem


def settings_from_args(args: argparse.Namespace, base: Any = None) -> tuple[Any, list[str]]:
    """RenderSettings from the shared picture options (None = keep the base's value)."""
    from renderer import RenderSettings
    from renderer.settings import parse_color

    s = base or RenderSettings()
    ch: dict[str, Any] = {}
    if args.size is not None:
        ch["width"], ch["height"] = args.size
    for opt, field in (("camera", "camera"), ("projection", "projection"), ("azimuth", "azimuth_deg"),
                       ("elevation", "elevation_deg"), ("distance", "distance"), ("shadows", "shadows"),
                       ("floor", "floor"), ("trail", "trail"), ("contacts", "contact_markers"), ("fog", "fog"),
                       ("aa", "aa")):
        v = getattr(args, opt, None)
        if v is not None:
            ch[field] = v
    if getattr(args, "background", None):
        ch["background"] = parse_color(args.background)
    ch["platform"] = args.platform
    ch["backend"] = getattr(args, "backend", None) or getattr(args, "default_backend", "auto")
    return s.replace(**ch).checked()


def run(args: argparse.Namespace) -> int:
    from flowcore.base.errors import InputError
    from renderer.errors import EncoderError, GLUnavailableError, RenderInputError

    try:
        return _run(args)
    except GLUnavailableError as exc:
        print(f"flowreel render: error: {exc}", file=sys.stderr)
        return EXIT_NO_GL
    except EncoderError as exc:
        print(f"flowreel render: error: {exc}", file=sys.stderr)
        return EXIT_ENCODER
    except RenderInputError as exc:
        raise InputError(str(exc)) from exc


def _progress(total: int, desc: str, quiet: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", leave=False, dynamic_ncols=True,
                disable=quiet or None)


def _run(args: argparse.Namespace) -> int:
    from flowcore.base.errors import InputError
    from flowcore.batch.character import motion_to_character
    from renderer import Scene, render_filmstrip, render_grid, render_poster, render_thumbnail, render_video
    from renderer.api import render_frames
    from renderer.errors import RenderInputError
    from renderer.settings import parse_color
    from renderer.skinning import MeshBinding

    t_start = time.perf_counter()
    settings, notes = settings_from_args(args)
    settings = settings.replace(fps=args.fps, speed=args.speed, frame_range=args.frames, caption=None,
                                show_frame_counter=not args.no_counter, crf=args.crf,
                                **({"preset": args.preset} if args.preset else {}))
    settings, more = settings.checked()
    notes += more
    for n in notes:
        print(f"flowreel render: note: {n}", file=sys.stderr)

    from renderer.api import poster_index

    poster_index(args.poster_frame, 1)  # a bad --poster-frame fails before any rendering
    out = Path(args.out)
    suffix = out.suffix.lower()
    single_file = suffix in VIDEO_SUFFIXES + STILL_SUFFIXES
    if suffix and not single_file and not out.is_dir() and "." in out.name:
        raise InputError(f"unsupported output type {suffix!r}; expected a folder or "
                         f"{', '.join(VIDEO_SUFFIXES + STILL_SUFFIXES)}", out)
    if single_file and len(args.motions) > 1 and args.layout == "separate":
        raise InputError("several motions and one output file: choose --layout side-by-side, overlay or grid, "
                         "or give a folder as --out", out)
    if args.ghost and args.layout != "overlay":
        raise InputError("--ghost needs --layout overlay")
    if args.colors:  # a bad colour fails before any file is read
        try:
            [parse_color(c.strip()) for c in args.colors.split(",")]
        except RenderInputError as exc:
            raise InputError(str(exc)) from exc
    entries = load_inputs(args)
    motions = [e[0] for e in entries]
    stems = [e[1] for e in entries]
    if single_file and len(entries) > 1 and args.layout == "separate":
        raise InputError(f"{len(entries)} motions (a multi-motion file) and one output file: give a folder as --out "
                         "(one video each) or choose --layout grid", out)
    labels = [e[2] for e in entries]
    if args.labels is not None:
        labels = [x.strip() for x in args.labels.split(",")]
        if len(labels) != len(entries):
            raise InputError(f"--labels has {len(labels)} entries for {len(entries)} motions")
    colors: list[Any] = [None] * len(entries)
    if args.colors:
        cs = [c.strip() for c in args.colors.split(",")]
        if len(cs) != len(entries):
            raise InputError(f"--colors has {len(cs)} entries for {len(entries)} motions")
        try:
            colors = [parse_color(c) for c in cs]
        except RenderInputError as exc:
            raise InputError(str(exc)) from exc

    # Captions: --caption, else each motion's stored prompt (one scene of several: their common prompt).
    prompts = [None if args.no_caption else (args.caption or stored_prompt(m)) for m in motions]
    common = prompts[0] if len(set(prompts)) == 1 else None
    chars = []
    for i, m in enumerate(motions):
        mesh = None
        style = args.style
        if args.mesh:
            mesh = MeshBinding.from_mesh(args.mesh, m.skeleton.rest_positions(), list(m.skeleton.parents),
                                         mode=args.mesh_mode, fit=args.mesh_fit, up=args.mesh_up)
            style = "mesh"
        opacity = 0.45 if (args.ghost and i > 0) else 1.0
        chars.append(motion_to_character(m, label=labels[i], color=colors[i], style=style, mesh=mesh,
                                         opacity=opacity))

    outputs: list[dict] = []
    if args.layout == "separate":
        jobs = [(Scene([c], caption=cap, time_shift="auto" if args.time_shift else False), stem)
                for c, stem, cap in zip(chars, stems, prompts)]
    elif args.layout == "grid":
        jobs = []
    else:
        lay = "side_by_side" if args.layout == "side-by-side" else "overlay"
        jobs = [(Scene(chars, layout=lay, caption=common, time_shift="auto" if args.time_shift else False),
                 args.layout)]
    codec_suffix = ".webm" if args.codec == "vp9" else ".mp4"
    out_dir = out.parent if single_file else out
    out_dir.mkdir(parents=True, exist_ok=True)

    def target(stem: str) -> Path:
        if single_file:
            return out
        return out_dir / (stem + (codec_suffix if not args.png_frames else ""))

    if args.layout == "grid":
        scenes = [Scene([c]) for c in chars]
        path = target("grid")
        n_est = max(c.n_frames for c in chars)
        with _progress(n_est, "grid", args.quiet) as bar:
            res = render_grid(scenes, settings, path, labels=labels, columns=args.columns, title=common,
                              progress=bar.update)
        outputs.append({"kind": "grid", **res.to_dict()})
        print(res.path)
    for scene, stem in jobs:
        path = target(stem)
        kind = path.suffix.lower()
        if args.png_frames and not single_file:
            frames_dir = out_dir / f"{stem}_frames"
            with _progress(scene.characters[0].n_frames, stem, args.quiet) as bar:
                files = render_frames(scene, settings, directory=frames_dir, progress=bar.update)
            outputs.append({"kind": "png_frames", "path": str(frames_dir), "frames": len(files)})
            print(frames_dir)
        elif kind in VIDEO_SUFFIXES:
            s = settings.replace(codec="vp9" if kind == ".webm" else "h264")
            with _progress(scene.characters[0].n_frames, stem, args.quiet) as bar:
                res = render_video(scene, s, path, progress=bar.update)
            outputs.append({"kind": "video", "codec": s.codec, **res.to_dict()})
            fps_r = res.frames / max(res.seconds, 1e-9)
            print(f"{res.path}  ({res.frames} frames {res.width}x{res.height} @ {res.fps:g} fps, "
                  f"{res.seconds:.1f} s = {fps_r:.0f} frames/s, {res.platform})")
        elif kind == ".png":
            outputs.append({"kind": "poster", "path": str(render_poster(scene, settings, path, args.poster_frame))})
            print(path)
        elif kind in (".gif", ".webp"):
            outputs.append({"kind": "thumbnail", "path": str(render_thumbnail(scene, settings, path))})
            print(path)
        base = out_dir / stem if not single_file else out.with_suffix("")
        if args.poster and kind != ".png":
            pp = render_poster(scene, settings, base.with_name(base.name + ".poster.png"), args.poster_frame)
            outputs.append({"kind": "poster", "path": str(pp)})
            print(pp)
        if args.thumbnail and kind not in (".gif", ".webp"):
            tp = render_thumbnail(scene, settings, base.with_name(base.name + "." + args.thumbnail))
            outputs.append({"kind": "thumbnail", "path": str(tp)})
            print(tp)
        if args.filmstrip:
            for c in scene.characters:
                fstem = base.name if len(scene.characters) == 1 else f"{base.name}_{c.label}"
                fr = render_filmstrip(c, settings, base.with_name(fstem + ".filmstrip.png"), n_poses=args.poses,
                                      pdf=base.with_name(fstem + ".filmstrip.pdf"))
                outputs.append({"kind": "filmstrip", **fr.to_dict()})
                print(fr.png)
                print(fr.pdf)
    if args.filmstrip and args.layout == "grid":
        for c in chars:
            base = out_dir / _stem(c.label or "motion")
            fr = render_filmstrip(c, settings, base.with_name(base.name + ".filmstrip.png"), n_poses=args.poses,
                                  pdf=base.with_name(base.name + ".filmstrip.pdf"))
            outputs.append({"kind": "filmstrip", **fr.to_dict()})
            print(fr.png)

    from renderer.backend import get_backend

    manifest = {"command": "render", "inputs": [str(Path(m)) for m in args.motions], "outputs": outputs,
                "settings": _settings_dict(settings), "notes": notes, "gl": get_backend(settings.platform).describe(),
                "seconds": round(time.perf_counter() - t_start, 3)}
    mpath = out.with_suffix(".json") if single_file else out_dir / "render.json"
    write_manifest(mpath, manifest)
    return 0


def write_manifest(path: Path, obj: Any) -> Path:
    """Atomic JSON write with normal file permissions."""
    import json

    from renderer.encode import finalize, tmp_beside

    tmp = tmp_beside(path, ".json")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    return finalize(tmp, path)


def _settings_dict(s: Any) -> dict:
    import dataclasses

    return {k: v for k, v in dataclasses.asdict(s).items()}
