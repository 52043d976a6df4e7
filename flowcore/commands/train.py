"""`flowreel train`: train the conditional rectified-flow model from a YAML config.

    flowreel train --config configs/tiny.yaml [--resume | --resume-from CKPT] [--out DIR] [key=value ...]
    flowreel train --config configs/default.yaml --nproc 2        # DistributedDataParallel via torchrun

The same arguments work for `torchrun --standalone --nproc_per_node=N -m flowcore.train ...`.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

HELP = "train the flow model (rectified flow, EMA, exact resume, optional multi-process DDP)"


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments shared by `flowreel train` and `python -m flowcore.train` (no heavy imports here)."""
    p.add_argument("--config", required=True, metavar="YAML",
                   help="training config (see configs/tiny.yaml, configs/default.yaml); unknown keys are errors")
    p.add_argument("--resume", action="store_true",
                   help="continue exactly from OUT/checkpoint (same data order, RNG, optimizer and EMA), or start "
                        "at step 0 if OUT has none yet; without --resume an OUT that already holds a checkpoint "
                        "is refused")
    p.add_argument("--resume-from", default=None, metavar="CKPT",
                   help="continue from this checkpoint directory instead (implies --resume)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (overrides the config's `out`)")
    p.add_argument("--debug-dump", default=None, metavar="DIR",
                   help="at the end, every rank writes its raw weights (rank<r>.safetensors) and their SHA-256 "
                        "(rank<r>.json) here, to check that DDP ranks stay identical")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="override config keys, values parsed as YAML, e.g. steps=2000 lr=3e-4 "
                        "model_overrides.n_layers=4")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help=HELP, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_arguments(p)
    p.add_argument("--nproc", type=int, default=1, metavar="N",
                   help="number of processes: N > 1 relaunches through torch.distributed.run (torchrun) with "
                        "DistributedDataParallel (gloo on CPU, nccl on GPU); the config's batch_size is global")
    p.set_defaults(func=run)


def _forwarded_argv(args: argparse.Namespace) -> list[str]:
    argv = ["--config", args.config]
    if args.resume:
        argv.append("--resume")
    if args.resume_from is not None:
        argv += ["--resume-from", args.resume_from]
    if args.out is not None:
        argv += ["--out", args.out]
    if args.debug_dump is not None:
        argv += ["--debug-dump", args.debug_dump]
    return argv + ["--"] + list(args.overrides)


def run(args: argparse.Namespace) -> int:
    if args.nproc < 1:
        from flowcore.errors import InputError

        raise InputError(f"--nproc must be >= 1, got {args.nproc}")
    if args.nproc > 1 and "LOCAL_RANK" not in os.environ:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={args.nproc}",
               "-m", "flowcore.train", *_forwarded_argv(args)]
        return subprocess.call(cmd)
    from flowcore import train

    return train.run_from_args(args)
