"""Cost of retargeting / editing against clip length: is it linear, and what does a second cost?

    python benchmarks/transport_length.py                      # 4, 15, 30, 60 s; shipped model
    python benchmarks/transport_length.py --seconds 4 30 --steps 20 --json out/bench_length.json

A real Mixamo walk (Kaya 'Catwalk Walk', 15.2 s at 60 fps; slowed by resampling for the longer
lengths, cropped for the shorter) is retargeted onto Goblin_m with `api.retarget` at the user's
defaults (flowcore.base.defaults.RETARGET, post-processing off so the model part is measured; pass
--postprocess to include it) and edited with `api.edit`. Printed per length: wall seconds, seconds
per second of motion, windows, peak RSS growth, and the ratio of the per-second cost to the 4-s
clip's measured in the same run (1.0 = linear). The machine may be shared: its load average is
printed with the results.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import torch

from flowcore.model import api
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion

DATA = Path(os.environ.get("FLOWREEL_DATA_ROOT", Path(__file__).resolve().parents[2] / "shared" / "data"))


def clip_of(seconds: float) -> Motion:
    """The Kaya catwalk at `seconds` long: cropped when shorter than 15.2 s, slowed when longer."""
    src = load_motion(DATA / "mixamo" / "Kaya" / "Catwalk Walk.bvh.gz", topology="flowreel22")
    if seconds <= src.duration:
        return src.cropped(0.0, seconds)
    slow = src.resampled(src.fps * seconds / src.duration)
    return Motion(slow.skeleton, slow.local_rot, slow.root_pos, src.fps, {})


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, nargs="+", default=[4.0, 15.0, 30.0, 60.0])
    ap.add_argument("--steps", type=int, default=None, help="FlowEdit steps (default: the user default)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--postprocess", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    engine = api.Engine.load()
    tgt = load_motion(DATA / "mixamo" / "Goblin_m" / "Catwalk Walk.bvh.gz", topology="flowreel22").skeleton
    kw = {} if a.steps is None else {"steps": a.steps}
    api.retarget(engine, clip_of(2.0), tgt, postprocess=False, **kw)  # warm-up
    rows = []
    for sec in a.seconds:
        src = clip_of(sec)
        for task in ("retarget", "edit"):
            rss0 = peak_rss_mb()
            t = time.perf_counter()
            if task == "retarget":
                out = api.retarget(engine, src, tgt, postprocess=a.postprocess, **kw)
            else:
                out = api.edit(engine, src, "", "a person walks forward happily", postprocess=a.postprocess, **kw)
            dt = time.perf_counter() - t
            assert out.n_frames == src.n_frames
            rows.append({"task": task, "seconds": round(src.duration, 2), "wall_s": round(dt, 2),
                         "s_per_s": round(dt / src.duration, 3), "windows": out.meta["windows"],
                         "rss_growth_mb": round(peak_rss_mb() - rss0, 1)})
    for task in ("retarget", "edit"):
        base = next(r for r in rows if r["task"] == task)["s_per_s"]
        for r in rows:
            if r["task"] == task:
                r["ratio_to_first"] = round(r["s_per_s"] / base, 2)
    print(f"{'task':9s} {'clip s':>7s} {'wall s':>7s} {'s/s':>6s} {'windows':>7s} {'RSS+ MB':>8s} {'ratio':>6s}")
    for r in rows:
        print(f"{r['task']:9s} {r['seconds']:7.1f} {r['wall_s']:7.2f} {r['s_per_s']:6.3f} {r['windows']:7d} "
              f"{r['rss_growth_mb']:8.1f} {r['ratio_to_first']:6.2f}")
    print(f"threads {a.threads}; load average {os.getloadavg()}; steps {a.steps or 'default'}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"rows": rows, "load": os.getloadavg(), "threads": a.threads}, indent=1))


if __name__ == "__main__":
    main()
