"""How far a retarget's root path drifts from Copy's on long in-place clips (docs/RESULTS.md, "Cost
against clip length").

    python scripts/path_drift.py [--checkpoint CK ...] [--data-root ../shared/data]

Kaya's in-place 'Catwalk Walk' (15 s) and the same clip slowed 4x to 60 s, retargeted onto Goblin_m
at the defaults (and at tau_min 0.8 / 2 steps, the settings of
tests/test_retarget_world.py::test_any_length_without_seams): mean and max distance (cm) of the
output's root x/z from Copy's, per checkpoint (default: the shipped model and runs/base_9004, the
step-9,004 model from `bash scripts/ablation_v2.sh base`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from flowcore.model import api
from flowcore.motion.baselines import copy_retarget
from flowcore.motion.motion import Motion
from flowcore.motion.loading import load_motion


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", action="append", default=None)
    ap.add_argument("--data-root", default="../shared/data")
    args = ap.parse_args()
    torch.set_num_threads(1)
    root = Path(args.data_root) / "mixamo"
    src = load_motion(root / "Kaya" / "Catwalk Walk.bvh.gz", topology="flowreel22")
    tgt = load_motion(root / "Goblin_m" / "Catwalk Walk.bvh.gz", topology="flowreel22").skeleton
    slow = src.resampled(4 * src.fps)
    slow = Motion(slow.skeleton, slow.local_rot, slow.root_pos, src.fps, {})  # 60 s at 60 fps
    print("| checkpoint | clip | settings | mean cm | max cm |\n|---|---|---|---|---|")
    for ck in args.checkpoint or [None, "runs/base_9004"]:
        engine = api.Engine.load(ck)
        for clip, m in (("15 s", src), ("60 s (4x slower)", slow)):
            for label, kw in (("defaults", {}), ("tau_min 0.8, 2 steps", {"tau_min": 0.8, "steps": 2})):
                out = api.retarget(engine, m, tgt, postprocess=False, **kw)
                d = np.linalg.norm(out.root_pos[:, [0, 2]] - copy_retarget(m, tgt).root_pos[:, [0, 2]], axis=-1)
                print(f"| {ck or 'shipped'} | {clip} | {label} | {d.mean():.2f} | {d.max():.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
