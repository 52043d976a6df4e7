"""Options and output handling shared by the model commands (generate, edit, retarget)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Iterator
from contextlib import contextmanager


def add_model_options(p: argparse.ArgumentParser, steps: int = 50) -> None:
    g = p.add_argument_group("model and sampling")
    g.add_argument("--checkpoint", default=None, help="checkpoint directory (default: the shipped default model)")
    g.add_argument("--steps", type=int, default=steps, help=f"integration steps (default {steps}; paper: 100)")
    g.add_argument("--seed", type=int, default=0, help="random seed (same seed = bit-identical output on a machine)")
    g.add_argument("--postprocess", action="store_true", help="foot locking + leg IK + smoothing")
    g.add_argument("--out", required=True, help="output folder (motion.npz, motion.bvh, manifest.json)")
    g.add_argument("--order", default="ZXY", help="rotation order of the written BVH (default ZXY)")


def load_source(path: str, what: str = "--source"):
    """A BVH (mapped onto the canonical topology) or a flowreel .npz motion file."""
    from flowcore.errors import InputError
    from flowcore.motion import load_motion

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: no such file", p)
    topo = None if p.suffix == ".npz" else "flowreel22"
    return load_motion(p, topology=topo)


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


def write_outputs(motions: list, out: str, order: str) -> list[dict]:
    """Save each motion as .npz + .bvh in `out` and a manifest.json listing them."""
    from flowcore.atomic import atomic_write_json
    from flowcore.motion import save_motion

    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, m in enumerate(motions):
        stem = "motion" if len(motions) == 1 else f"motion_{i:03d}"
        save_motion(m, d / f"{stem}.npz")
        save_motion(m, d / f"{stem}.bvh", order=order)
        rows.append({"npz": f"{stem}.npz", "bvh": f"{stem}.bvh", "frames": m.n_frames, "fps": m.fps, "meta": m.meta})
    atomic_write_json(d / "manifest.json", {"outputs": rows})
    for r in rows:
        print(d / r["npz"])
    return rows
