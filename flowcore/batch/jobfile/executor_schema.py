"""The `executor:` block of a job file: where the job's tasks run (flowcore.batch.executors).

    executor:
      kind: slurm            # local (default: this machine's worker pool) | slurm
      members: 8             # array members per stage: the tasks are split into this many slices
      max_parallel: 4        # array throttle (%N): at most this many members of a stage at once
      retries: 1             # a member that fails (crash, node failure) is requeued this many times
      partition: gpu
      account: my-lab
      qos: normal
      time: "02:00:00"       # per member: [days-]hours:minutes:seconds or minutes
      cpus: 4
      mem: 16G
      gpus: 0
      stages:                # per stage, over the values above: model, render, pages
        model: {gpus: 1}
        render: {gpus: 1, time: "00:30:00"}
        pages: {cpus: 1, mem: 4G}

Only shapes and values here; flowcore.batch.executors.slurm turns them into sbatch options.
"""

from __future__ import annotations

import re
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictInt, StrictStr

#: Slurm's time formats: minutes, MM:SS, HH:MM:SS, D-HH, D-HH:MM, D-HH:MM:SS
_TIME_RE = re.compile(r"^(\d+-)?\d+(:\d{1,2}){0,2}$")
#: --mem: a number with an optional K/M/G/T suffix
_MEM_RE = re.compile(r"^\d+[KMGT]?$")
#: partition / account / qos names: what Slurm accepts, nothing a shell would read
_NAME_RE = re.compile(r"^[A-Za-z0-9_.+-]{1,64}$")
STAGE_NAMES = ("model", "render", "pages")
MAX_MEMBERS = 10_000


def _check(pattern: re.Pattern, what: str):
    def check(value: str) -> str:
        if not pattern.match(value):
            raise ValueError(f"expected {what}, got {value!r}")
        return value
    return check


SlurmTime = Annotated[StrictStr, AfterValidator(_check(_TIME_RE, "a Slurm time such as 90, 01:30:00 or 1-00:00:00"))]
SlurmMem = Annotated[StrictStr, AfterValidator(_check(_MEM_RE, "memory such as 4000, 8G or 512M"))]
SlurmName = Annotated[StrictStr, AfterValidator(_check(_NAME_RE, "a name of letters, digits and _.+-"))]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class StageResources(_Model):
    """What one member of a stage asks Slurm for (unset: the block's value, else Slurm's default)."""

    partition: SlurmName | None = None
    account: SlurmName | None = None
    qos: SlurmName | None = None
    time: SlurmTime | None = None
    cpus: Annotated[StrictInt, Field(ge=1, le=1024)] | None = None
    mem: SlurmMem | None = None
    gpus: Annotated[StrictInt, Field(ge=0, le=64)] | None = None


class ExecutorBlock(StageResources):
    kind: Literal["local", "slurm"] = "local"
    members: Annotated[StrictInt, Field(ge=1, le=MAX_MEMBERS)] = 4
    max_parallel: Annotated[StrictInt, Field(ge=1, le=MAX_MEMBERS)] | None = None
    retries: Annotated[StrictInt, Field(ge=0, le=10)] = 1
    stages: dict[Literal["model", "render", "pages"], StageResources] = {}

    def resources(self, stage: str) -> dict[str, object]:
        """The resources of `stage` ('model', 'render' or 'pages'): its own, else the block's."""
        base = {k: getattr(self, k) for k in StageResources.model_fields}
        own = self.stages.get(stage)
        if own is not None:
            base.update({k: v for k, v in own.model_dump().items() if v is not None})
        if stage == "pages":
            base["gpus"] = None  # pages never need a GPU
        return {k: v for k, v in base.items() if v is not None}
