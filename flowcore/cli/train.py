"""`flowreel train`: train the conditional rectified-flow model from a YAML config.

    flowreel train --config configs/tiny.yaml [--resume | --resume-from CKPT] [--out DIR] [key=value ...]
    flowreel train --config configs/default.yaml --nproc 2        # DistributedDataParallel via torchrun

The same arguments work for `torchrun --standalone --nproc_per_node=N -m flowcore.cli.train ...`
(the module torchrun runs: it is this command without `--nproc`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

HELP = "train the flow model (rectified flow, EMA, exact resume, optional multi-process DDP)"


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments shared by `flowreel train` and `python -m flowcore.cli.train` (no heavy imports here)."""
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
        from flowcore.base.errors import InputError

        raise InputError(f"--nproc must be >= 1, got {args.nproc}")
    if args.nproc > 1 and "LOCAL_RANK" not in os.environ:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={args.nproc}",
               "-m", "flowcore.cli.train", *_forwarded_argv(args)]
        return subprocess.call(cmd)
    return run_from_args(args)


def run_from_args(args: argparse.Namespace) -> int:
    """One process's training (what each torchrun rank runs)."""
    from flowcore.training.train import load_config, train

    overrides = list(args.overrides)
    if args.out is not None:
        overrides.append(f"out={args.out}")
    cfg = load_config(args.config, overrides)
    resume: bool | str = args.resume_from if args.resume_from else bool(args.resume)
    train(cfg, resume=resume, debug_dump=args.debug_dump)
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m flowcore.cli.train` / `torchrun ... -m flowcore.cli.train` (the arguments of `flowreel train`)."""
    from flowcore.base.errors import FlowreelError

    p = argparse.ArgumentParser(prog="python -m flowcore.cli.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_arguments(p)
    args = p.parse_args(argv)
    try:
        return run_from_args(args)
    except FlowreelError as exc:
        print(f"flowreel train: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
