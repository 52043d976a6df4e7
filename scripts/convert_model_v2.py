"""Re-express a cm-v1 checkpoint's normalisation in the scaled-v2 feature units (flowcore.model.features).

Why this is possible: a network sees only *normalised* features. For the default (Bandai) skeleton,
a v2 feature is the v1 feature divided by the Bandai hip height h_b, with heights measured from the
world floor instead of the clip's lowest foot joints (v1 re-floored every clip; Bandai's floor
estimate is the toe-joint height f_b above y = 0). So with
    mean_v2 = (mean_v1 + f_b [height channels only]) / h_b,   std_v2 = std_v1 / h_b   (length channels)
and the skeleton statistics divided by h_b, every Bandai input normalises to exactly what the network
saw in training: the converted model behaves identically on the default skeleton (and stands f_b
higher, on the real floor). Other characters are seen at the Bandai scale, which is what the v2
representation intends. Weights are untouched; only model.json changes (atomically).

    python scripts/convert_model_v2.py CHECKPOINT_DIR [--data-root ../shared/data]
f_b is measured on Bandai clips of the data root (the median v1 floor estimate).
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np

from flowcore.base.atomic import atomic_write_json
from flowcore.model.features import REPRESENTATION, FeatureLayout, floor_height, length_mask
from flowcore.motion.loading import load_motion
from flowcore.motion.skeleton import Skeleton


def bandai_floor(data_root: Path, n: int = 60) -> float:
    """Median v1 floor estimate (cm above y = 0) over `n` Bandai clips (every k-th file, sorted)."""
    files = sorted(glob.glob(str(data_root / "bandai2" / "data" / "*.bvh.gz")))
    if not files:
        raise SystemExit(f"no Bandai clips under {data_root}")
    picks = files[:: max(1, len(files) // n)][:n]
    floors = []
    for f in picks:
        m = load_motion(f, topology="flowreel22")
        floors.append(floor_height(m.positions(), m.skeleton))
    return float(np.median(floors))


def convert(sidecar: dict, h: float, floor: float) -> dict:
    lay = FeatureLayout(int(sidecar["feature_layout"]["J"]))
    norm = {k: np.asarray(v, np.float64) for k, v in sidecar["normalization"].items()}
    mask = length_mask(lay.J)
    height = np.zeros(lay.D, bool)
    height[lay.gen_root_y] = True
    height[np.arange(lay.gen_ric.start, lay.gen_ric.stop).reshape(lay.J, 3)[:, 1]] = True
    height[lay.ret_pos_idx[:, 1]] = True
    mean, std = norm["mean"].copy(), norm["std"].copy()
    mean[height] += floor
    mean[mask] /= h
    std[mask] /= h
    S = np.zeros((lay.J, 12), bool)
    S[:, 0:3] = True
    S = S.ravel()
    sm, ss = norm["skel_mean"].copy(), norm["skel_std"].copy()
    sm[S] /= h
    ss[S] /= h
    out = dict(sidecar)
    out["normalization"] = {"mean": mean.tolist(), "std": std.tolist(), "skel_mean": sm.tolist(), "skel_std": ss.tolist()}
    out["feature_layout"] = {**sidecar["feature_layout"], **lay.to_dict()}
    out["feature_layout"]["conversion"] = {"from": "cm-v1", "to": REPRESENTATION, "bandai_hip_height_cm": h, "bandai_floor_cm": floor,
                         "how": "scripts/convert_model_v2.py (weights unchanged)"}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--data-root", type=Path, default=Path("../shared/data"))
    a = ap.parse_args()
    path = a.checkpoint / "model.json"
    side = json.loads(path.read_text())
    if side["feature_layout"].get("representation", "cm-v1") != "cm-v1":
        raise SystemExit(f"{path} is already {side['feature_layout']['representation']}")
    h = Skeleton.from_dict(side["default_skeleton"]).hip_height()
    f = bandai_floor(a.data_root)
    atomic_write_json(path, convert(side, h, f))
    print(f"{path}: cm-v1 -> {REPRESENTATION} (hip height {h:.3f} cm, floor {f:.3f} cm)")


if __name__ == "__main__":
    main()
