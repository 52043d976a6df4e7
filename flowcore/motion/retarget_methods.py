"""The model-free retarget methods by name (defaults.RETARGET_METHODS less the model's own): the
Copy family (flowcore.motion.baselines) and `rule` (flowcore.motion.retarget_rule, root and legs
placed by build). One dispatcher above both, so that neither imports the other's caller."""

from __future__ import annotations

from flowcore.base.errors import InputError
from flowcore.motion.baselines import copy_floor_retarget, copy_ik_retarget, copy_retarget
from flowcore.motion.motion import Motion
from flowcore.motion.retarget_rule import rule_retarget
from flowcore.motion.skeleton import Skeleton

METHODS = {"copy": copy_retarget, "copy_ik": copy_ik_retarget, "copy_floor": copy_floor_retarget,
           "rule": rule_retarget}


def baseline_retarget(method: str, source: Motion, target: Skeleton) -> Motion:
    """`source` retargeted onto `target` by the model-free method `method`."""
    if method not in METHODS:
        raise InputError(f"unknown baseline retarget method {method!r}; expected one of {', '.join(METHODS)}")
    return METHODS[method](source, target)
