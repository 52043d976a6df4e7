"""How fast position-only formats come in (issue 22): read -> fit -> write for 100 clips of 10 s, beside
reading a BVH of the same length, in one run on this machine.

    nice -n 5 python benchmarks/formats.py                 # 100 clips of 10 s (about a minute on 2 cores)
    python benchmarks/formats.py --clips 20 --json out/bench_formats.json

Clips: HumanML3D joints .npy [200, 22, 3] float32 (10 s at 20 fps), made by SMPL-style forward kinematics
of seeded smooth rotations (rigid bones, as SMPL / HumanML3D joints are); the same clips as 263-dim
features. Per clip, wall seconds of:
  read      flowcore.motion.formats reading the file (detection, bounded .npy read, 263 -> joints)
  fit       flowcore.motion.ikfit.fit_clip: skeleton + local rotations fitted to the joints
  write     the fitted motion written as BVH (cm)
and, beside them, reading a BVH of the same length: the BVH just written (22 joints, 200 frames) and,
where ../shared/data is present, 10 s of a Bandai capture (full rig, 30 fps) mapped to flowreel22 as
`flowreel render walk.bvh.gz` reads it. Ratios are per clip against the BVH read. The goal: fitting a
10-s clip costs under 1 s. torch runs on 1 thread (as the benchmark's caller sets OMP_NUM_THREADS or not).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SECONDS, FPS = 10.0, 20.0
def clip(seed: int, T: int) -> np.ndarray:
    """[T, 22, 3] metres: a seeded walking, turning SMPL body (devkit/smpl22.py, as the tests use)."""
    from devkit.smpl22 import smpl_clip

    return smpl_clip(T, seed=seed, fps=FPS)


def median_ms(xs: list[float]) -> float:
    return 1000.0 * statistics.median(xs)


def run_format(files: list[Path], fmt: str, out: Path) -> dict:
    """Per-clip read / fit / write seconds of `files` read as `fmt`."""
    from flowcore.motion.formats import get_format, write_motion
    from flowcore.motion.formats.load import read_options
    from flowcore.motion.ikfit import fit_clip

    reader = get_format(fmt).read
    opt = read_options()
    read_s, fit_s, write_s, errs = [], [], [], []
    t_all = time.perf_counter()
    for k, f in enumerate(files):
        t0 = time.perf_counter()
        members = reader(f, opt)
        t1 = time.perf_counter()
        motion, fit = fit_clip(members[0].joints, f)
        t2 = time.perf_counter()
        write_motion(motion, out / f"{fmt}_{k:03d}.bvh")
        t3 = time.perf_counter()
        read_s.append(t1 - t0)
        fit_s.append(t2 - t1)
        write_s.append(t3 - t2)
        errs.append(fit["max_mm"])
    total = time.perf_counter() - t_all
    return {"clips": len(files), "total_s": total, "clips_per_s": len(files) / total, "per_clip_s": total / len(files),
            "read_ms": median_ms(read_s), "fit_ms": median_ms(fit_s), "write_ms": median_ms(write_s),
            "fit_ms_max": 1000.0 * max(fit_s), "fit_error_max_mm": max(errs)}


def bvh_read_ms(path: Path, repeats: int, **kw) -> float:
    from flowcore.motion.loading import load_motion

    xs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        load_motion(path, **kw)
        xs.append(time.perf_counter() - t0)
    return median_ms(xs)


def bandai_10s(tmp: Path) -> Path | None:
    """10 s of a Bandai capture (full rig, its own 30 fps) as a .bvh, or None without the data. The first
    capture of at least 10 s (its `Frames:` header line read without parsing the motion) is cut to 10 s."""
    import gzip

    root = Path(os.environ.get("FLOWREEL_DATA_ROOT", REPO.parent / "shared" / "data")) / "bandai2" / "data"
    if not root.is_dir():
        return None
    from flowcore.motion.formats import write_motion
    from flowcore.motion.motion import Motion
    from flowcore.motion.loading import load_motion

    for p in sorted(root.glob("*.bvh.gz")):
        head = {}
        with gzip.open(p, "rt") as f:
            for ln in f:
                if ln.startswith(("Frames:", "Frame Time:")):
                    key, value = ln.split(":", 1)
                    head[key] = value
                    if len(head) == 2:
                        break
        if "Frames" in head and int(head["Frames"]) * float(head["Frame Time"]) >= SECONDS:
            m = load_motion(p)
            n = int(round(SECONDS * m.fps))
            c = Motion(m.skeleton, m.local_rot[:n], m.root_pos[:n], m.fps, {}, None)
            write_motion(c, tmp / "bandai_10s.bvh")
            return tmp / "bandai_10s.bvh"
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clips", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from flowcore.motion.formats import hml_math as H

    warnings.simplefilter("ignore")
    T = int(SECONDS * FPS)
    with tempfile.TemporaryDirectory(prefix="bench-formats-") as d:
        tmp = Path(d)
        joints, feats = [], []
        for k in range(args.clips):
            j = clip(k, T)
            np.save(tmp / f"j{k:03d}.npy", j.astype(np.float32))
            np.save(tmp / f"f{k:03d}.npy", H.features_from_joints(H.canonicalise(j)).astype(np.float32))
            joints.append(tmp / f"j{k:03d}.npy")
            feats.append(tmp / f"f{k:03d}.npy")
        run_format(joints[:2], "humanml3d", tmp)  # imports and first-call costs out of the timings
        res = {"clip": f"{SECONDS:g} s at {FPS:g} fps ({T} frames, 22 joints)",
               "humanml3d": run_format(joints, "humanml3d", tmp),
               "humanml3d-263": run_format(feats, "humanml3d-263", tmp)}
        res["bvh_same_ms"] = bvh_read_ms(tmp / "humanml3d_000.bvh", 20)
        bandai = bandai_10s(tmp)
        res["bvh_bandai_ms"] = bvh_read_ms(bandai, 10, topology="flowreel22") if bandai else None
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"clips: {args.clips} x {res['clip']}; load average {load:.2f} (shared machine: compare rows of one run)")
    print(f"{'format':<15}{'clips/s':>9}{'s/clip':>9}{'read ms':>9}{'fit ms':>9}{'write ms':>10}"
          f"{'fit max ms':>12}{'x BVH read':>12}{'fit err mm':>12}")
    for name in ("humanml3d", "humanml3d-263"):
        r = res[name]
        ratio = 1000.0 * r["per_clip_s"] / res["bvh_same_ms"]
        r["ratio_to_bvh_read"] = ratio
        print(f"{name:<15}{r['clips_per_s']:>9.1f}{r['per_clip_s']:>9.3f}{r['read_ms']:>9.1f}{r['fit_ms']:>9.1f}"
              f"{r['write_ms']:>10.1f}{r['fit_ms_max']:>12.1f}{ratio:>12.2f}{r['fit_error_max_mm']:>12.2g}")
    print(f"BVH read, the same clip (22 joints, {T} frames): {res['bvh_same_ms']:.1f} ms")
    if res["bvh_bandai_ms"] is not None:
        r = res["humanml3d"]
        print("BVH read, 10 s of Bandai capture (full rig -> flowreel22, 10 s at 30 fps): "
              f"{res['bvh_bandai_ms']:.1f} ms; "
              f"read -> fit -> write / this = {1000.0 * r['per_clip_s'] / res['bvh_bandai_ms']:.2f}")
    worst = max(res[n]["fit_ms_max"] for n in ("humanml3d", "humanml3d-263")) / 1000.0
    print(f"goal (fitting a 10-s clip under 1 s): {'met' if worst < 1.0 else 'NOT met'} (slowest fit {worst:.3f} s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
