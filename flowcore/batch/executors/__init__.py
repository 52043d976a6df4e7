"""Where a job's tasks run: behind one small interface (`JobExecutor.run`), the local worker pool
(local) and a Slurm cluster (slurm: stages as job arrays with dependencies). The runner
(flowcore.batch.runner.run_job) picks one by name."""

from __future__ import annotations

from flowcore.batch.executors.base import JobExecutor, Outcome, RunOptions
from flowcore.batch.executors.registry import get_executor

__all__ = ["JobExecutor", "Outcome", "RunOptions", "get_executor"]
