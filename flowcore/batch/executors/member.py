"""A cluster member's signals. Slurm sends SIGTERM when it preempts, cancels or times out a job
(then SIGKILL after KillWait), and the member script is submitted with `--signal=B:USR1@<grace>`
so that SIGUSR1 comes first, some time before the limit. Either signal only sets a flag: the runner
finishes the task it is on (every write is temp + rename, task.json last) and starts no other. A
SIGKILL before that abandons the task: nothing of it is trusted (no task.json), and the next run
removes its temporaries. The member script requeues a member that stopped on SIGUSR1."""

from __future__ import annotations

import signal
import sys


class StopFlag:
    """Callable flag: True once SIGTERM or SIGUSR1 arrived (`signal_name` says which)."""

    def __init__(self) -> None:
        self.signal_name: str | None = None

    def __call__(self) -> bool:
        return self.signal_name is not None

    def _on(self, signum: int, _frame) -> None:
        if self.signal_name is None:
            self.signal_name = signal.Signals(signum).name
            print(f"flowreel: {self.signal_name}: finishing the current task, then stopping", file=sys.stderr,
                  flush=True)

    @classmethod
    def install(cls) -> "StopFlag":
        flag = cls()
        for sig in (signal.SIGTERM, signal.SIGUSR1):
            signal.signal(sig, flag._on)
        return flag
