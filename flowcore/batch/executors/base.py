"""The executor interface: what `flowreel run` asks of any place that runs a job's tasks.

Like submitit's Executor, one call: `run(job, out_root, options)`. The local executor runs the tasks
in this process and its worker pool; the Slurm executor submits them and (with `wait`) follows them.
Both go through the same content-addressed cache (flowcore.batch.planning), so outputs, keys and
run.json are the same wherever a task ran.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence


EXECUTOR_KINDS = ("local", "slurm")


@dataclass
class RunOptions:
    """What the command line asks of a run (flowcore.cli.run); an executor uses what applies to it."""

    executor: str | None = None  # None: the job file's `executor.kind`
    jobs: int = 1  # render worker processes (local), per member (slurm: its cpus by default)
    batch_tasks: int | None = None
    threads: int | None = None
    force: Sequence[str] | None = None
    only: Sequence[str] | None = None
    shard: tuple[int, int] | None = None
    merge: bool = False
    pages: bool = True
    stage: str | None = None  # a cluster member's stage: model:K | render, or parts joined by "+"
    data_root: Path | None = None
    wait: bool = False  # slurm: block until the merge is done, showing progress
    members: int | None = None  # slurm: override the job file's executor.members
    progress: bool | None = None
    poll_s: float = 0.5  # slurm --wait: seconds between looks at the queue (scontrol: ~10 ms each)


@dataclass
class Outcome:
    """What a run (or a submission) came to. `code`: the process exit status `flowreel run` returns."""

    code: int
    lines: list[str] = field(default_factory=list)  # what to print (stdout)
    summary: dict[str, Any] = field(default_factory=dict)  # --json


class JobExecutor(ABC):
    """Runs (or submits) a job's tasks. Subclasses: local.LocalExecutor, slurm.SlurmExecutor."""

    name: str = ""

    @abstractmethod
    def run(self, job: Any, out_root: Path, options: RunOptions) -> Outcome:
        """Run `job` (flowcore.batch.jobs.Job) into `out_root` as `options` say."""
