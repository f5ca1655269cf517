"""What a task provides to pigps: the contract of a task plugin (docs/own_task.md).

A package adds a task without editing pigps by naming a `TaskPlugin` (or a `TaskFamily`
of them) in the entry-point group `pigps.tasks` of its metadata:

    [project.entry-points."pigps.tasks"]
    my-task = "my_package.task:TASK"

The built-in point mass, door and bottle register the same way (pyproject.toml).
`pigps.tasks.registry` finds them; `pigps tasks` lists what is installed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from pigps.interfaces import Simulator
from pigps.lingauss import LinearGaussianController
from pigps.tasks.spec import TaskSpec


class TaskOptionsModel(BaseModel):
    """Base of a task's options: strict, frozen, unknown fields refused.

    Strict because `--set task_options.flag=no` arrives as the string "no", and a bool
    must not pass for a number.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


@dataclass(frozen=True)
class TaskDefinition:
    """The task as the learner sees it.

    spec: dimensions, horizon, instance space; fixed_instances: [I, dP], the instances
    of local sampling (e.g. the demonstrated poses); initial_controllers: one per fixed
    instance, or None when the workers record them as demonstrations (the simulator
    then has `demonstration(params, variance) -> LinearGaussianController`).
    """

    spec: TaskSpec
    fixed_instances: np.ndarray
    initial_controllers: list[LinearGaussianController] | None


@dataclass(frozen=True)
class TaskPlugin:
    """One task, as every part of pigps needs it.

    name: what `pigps train NAME` takes; options: its pydantic model (subclass
    `TaskOptionsModel`), validated by the learner and again by every worker;
    define(options, initial_variance): the learner's `TaskDefinition`;
    simulator(options): a worker's `Simulator` (import heavy libraries inside it: the
    learner's host loads the plugin too); preset: the config tree `pigps train NAME`
    starts from (its `task` and `task_options` sections included); success: one
    sentence saying what the simulator counts as a success ("" when it counts none).
    """

    name: str
    summary: str
    options: type[BaseModel]
    define: Callable[[Any, float], TaskDefinition]
    simulator: Callable[[Any], Simulator]
    preset: Mapping[str, Any] = field(default_factory=dict)
    success: str = ""


@dataclass(frozen=True)
class TaskFamily:
    """Tasks named `PREFIX:ID` made on demand (e.g. `gym:Reacher-v5`), registered under
    the entry-point name PREFIX. make(ID) -> the task named `PREFIX:ID`; ValueError for
    an ID the family cannot make."""

    prefix: str
    summary: str
    make: Callable[[str], TaskPlugin]
