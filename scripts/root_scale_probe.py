"""How Mixamo scales the root when it retargets, against Copy's hip-height ratio.

    python scripts/root_scale_probe.py [--data-root ../shared/data] [--limit 400]

For ground-truth pairs (validation + test, hash order, the first --limit), per source -> target
character: Copy's ratio (target / source hip height), the least-squares vertical scale of the
ground truth's root height on the source's, the least-squares scale of its floor path (pairs that
travel more than 30 cm), and the mean height difference ground truth - Copy (cm). Last lines: how well
the hip-height ratio and a leg-length ratio predict the vertical scale (median |log error|).
Used in docs/RESULTS.md ("Fine-tuning on scaled-v2 features and skeleton augmentation").
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from flowcore.evaluation.retargeting import user_pairs
from flowcore.motion.loading import load_motion
from flowcore.training.data import find_mixamo


def leg_length(sk) -> float:
    """Mean over sides of thigh + shin + ankle height above the lowest rest joint (cm)."""
    rp, idx = sk.rest_positions(), {n: i for i, n in enumerate(sk.joint_names)}
    out = []
    for side in ("Left", "Right"):
        a, b, c = (idx[side + n] for n in ("UpLeg", "Leg", "Foot"))
        out.append(np.linalg.norm(rp[b] - rp[a]) + np.linalg.norm(rp[c] - rp[b]) + rp[c, 1] - rp[:, 1].min())
    return float(np.mean(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="../shared/data")
    ap.add_argument("--limit", type=int, default=400)
    args = ap.parse_args()
    specs = find_mixamo(args.data_root)
    pairs = (user_pairs(specs, "val")[0] + user_pairs(specs, "test")[0])[:args.limit]
    cache: dict[str, object] = {}

    def load(p: str):
        if p not in cache:
            cache[p] = load_motion(p, topology="flowreel22")
        return cache[p]

    by = collections.defaultdict(list)
    err_hip, err_leg = [], []
    for pr in pairs:
        s, g = load(pr.source_path), load(pr.target_path)
        ratio = g.skeleton.hip_height() / s.skeleton.hip_height()
        sy, gy = s.root_pos[:, 1], g.root_pos[:, 1]
        sxz = s.root_pos[:, [0, 2]] - s.root_pos[0, [0, 2]]
        gxz = g.root_pos[:, [0, 2]] - g.root_pos[0, [0, 2]]
        ky = float(sy @ gy / (sy @ sy))
        kxz = float(sxz.ravel() @ gxz.ravel() / max(float(sxz.ravel() @ sxz.ravel()), 1e-9))
        travel = float(np.linalg.norm(sxz[-1]))
        by[(pr.source, pr.target)].append((ratio, ky, kxz, travel, float(np.mean(gy - sy * ratio))))
        err_hip.append(abs(np.log(ky / ratio)))
        err_leg.append(abs(np.log(ky / (leg_length(g.skeleton) / leg_length(s.skeleton)))))
    print("| source -> target | pairs | Copy ratio | vertical scale | path scale | GT - Copy height cm |")
    print("|---|---|---|---|---|---|")
    for (a, b), rows in sorted(by.items()):
        kx = [r[2] for r in rows if r[3] > 30]
        path = f"{np.median(kx):.3f}" if kx else "-"
        print(f"| {a} -> {b} | {len(rows)} | {rows[0][0]:.3f} | {np.median([r[1] for r in rows]):.3f} | {path} | "
              f"{np.median([r[4] for r in rows]):+.2f} |")
    print(f"\n{len(pairs)} pairs; median |log(vertical scale / ratio)|: hip-height ratio (Copy) "
          f"{np.median(err_hip):.3f}, leg-length ratio {np.median(err_leg):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
