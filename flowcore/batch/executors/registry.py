"""The executors by name: the one module that knows every kind (base.py knows none, so that
local.py and slurm.py import base without a circle)."""

from __future__ import annotations

from flowcore.base.errors import InputError
from flowcore.batch.executors.base import EXECUTOR_KINDS, JobExecutor


def get_executor(kind: str) -> JobExecutor:
    """The executor called `kind` ('local' or 'slurm')."""
    if kind == "local":
        from flowcore.batch.executors.local import LocalExecutor

        return LocalExecutor()
    if kind == "slurm":
        from flowcore.batch.executors.slurm import SlurmExecutor

        return SlurmExecutor()
    raise InputError(f"--executor: expected one of {', '.join(EXECUTOR_KINDS)}, got {kind!r}")
