"""Make the input files of jobs/compare-methods.yaml: three "methods'" outputs for the same six prompts,
each in a format researchers have (issue 22), written by flowreel's own writers from real motion capture
(Bandai-Namco dataset 2, a different performance style per method, so the methods differ visibly):

    method-a/results.npy      MDM's results.npy: {motion [6, 22, 3, Tmax], text, lengths, num_samples 6,
                              num_repetitions 1}, zero-padded past each sample's length as MDM pads
    method-b/<prompt>.npy     HumanML3D joints [T, 22, 3], metres, Y up, 20 fps (T2M-GPT / MoMask style)
    method-c/<prompt>.npy     HumanML3D 263-dim features [T, 263] (new_joint_vecs, unnormalised)

The capture itself ("capture", the normal style) is read straight from the BVH by the job. These are
stand-ins for other systems' outputs: replace the files with your own. They are derived from the
Bandai-Namco data (CC BY-NC 4.0), so they are generated here rather than committed.

    python scripts/make_compare_fixtures.py [--data-root ../shared/data] [--out jobs/compare-methods]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: (slug, bandai2 content, prompt): the six prompts every method answers.
PROMPTS = (
    ("walk", "walk", "a person walks forward"),
    ("run", "run", "a person runs forward"),
    ("turn-left", "walk-turn-left", "a person walks and turns left"),
    ("wave-both", "wave-both-hands", "a person waves with both hands"),
    ("raise-both", "raise-up-both-hands", "a person raises both hands"),
    ("wave-right", "wave-right-hand", "a person waves with the right hand"),
)
#: method -> (bandai2 style its clips come from, how it is written)
METHODS = {"capture": ("normal", "bvh"), "method-a": ("active", "mdm"), "method-b": ("youthful", "humanml3d"),
           "method-c": ("elderly", "humanml3d-263")}
SECONDS = 3.0  # at most this long (the clips are 1.3 .. 14 s)
FPS = 20.0  # HumanML3D's rate


def source_bvh(data_root: Path, content: str, style: str) -> Path:
    return data_root / "bandai2" / "data" / f"dataset-2_{content}_{style}_001.bvh.gz"


def make(data_root: Path, out: Path) -> dict:
    """Write the fixtures under `out`; returns a manifest {method: {prompt slug: file or member}}."""
    from flowcore.motion.formats import write_motion
    from flowcore.motion.loading import load_motion

    out.mkdir(parents=True, exist_ok=True)
    manifest: dict = {"prompts": {s: p for s, _, p in PROMPTS}, "methods": {}}
    mdm_joints, mdm_text = [], []
    for method, (style, fmt) in METHODS.items():
        files = {}
        for slug, content, prompt in PROMPTS:
            src = source_bvh(data_root, content, style)
            if fmt == "bvh":
                files[slug] = str(src)
                continue
            m = load_motion(src, topology="flowreel22").cropped(0.0, SECONDS)
            if fmt == "mdm":
                with tempfile.TemporaryDirectory() as tmp:  # the repo's joints writer, then MDM's layout
                    write_motion(m, Path(tmp) / "j.npy", format="humanml3d", fps=FPS)
                    mdm_joints.append(np.load(Path(tmp) / "j.npy"))
                mdm_text.append(prompt)
                files[slug] = len(mdm_joints) - 1
            else:
                dst = out / method / f"{slug}.npy"
                dst.parent.mkdir(parents=True, exist_ok=True)
                write_motion(m, dst, format=fmt, fps=FPS)
                files[slug] = str(dst.relative_to(out.parent))
        manifest["methods"][method] = {"style": style, "format": fmt, "files": files}
    lengths = np.array([j.shape[0] for j in mdm_joints], dtype=np.int64)
    tmax = int(lengths.max())
    motion = np.zeros((len(mdm_joints), 22, 3, tmax), dtype=np.float32)  # MDM pads past each length
    for k, j in enumerate(mdm_joints):
        motion[k, :, :, : j.shape[0]] = np.transpose(j, (1, 2, 0))
    results = out / "method-a" / "results.npy"
    results.parent.mkdir(parents=True, exist_ok=True)
    tmp = results.with_name(".results.npy.tmp")
    with open(tmp, "wb") as f:  # as MDM's sample/generate.py saves it (a pickled dict)
        np.save(f, {"motion": motion, "text": mdm_text, "lengths": lengths, "num_samples": len(mdm_joints),
                    "num_repetitions": 1}, allow_pickle=True)
    tmp.replace(results)
    manifest["methods"]["method-a"]["results"] = str(results.relative_to(out.parent))
    manifest["methods"]["method-a"]["lengths"] = lengths.tolist()
    return manifest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-root", type=Path, default=REPO.parent / "shared" / "data")
    p.add_argument("--out", type=Path, default=REPO / "jobs" / "compare-methods")
    a = p.parse_args(argv)
    missing = [str(source_bvh(a.data_root, c, s)) for s, _ in METHODS.values() for _, c, _ in PROMPTS
               if not source_bvh(a.data_root, c, s).exists()]
    if missing:
        print(f"error: {missing[0]}: not found ({len(missing)} source clips missing); pass --data-root", file=sys.stderr)
        return 2
    man = make(a.data_root, a.out)
    total = sum(f.stat().st_size for f in a.out.rglob("*.npy"))
    print(json.dumps({"out": str(a.out), "bytes": total, "mdm_lengths": man["methods"]["method-a"]["lengths"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
