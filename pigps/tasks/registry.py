"""Tasks by name: the plugins installed in the entry-point group `pigps.tasks`.

Every task, the built-in ones included, is found here the same way (pigps.tasks.plugin
says what a plugin provides). A name `PREFIX:ID` is made by the family registered as
PREFIX (`gym:Reacher-v5`).
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cache
from importlib.metadata import EntryPoint, entry_points

from pydantic import BaseModel, ValidationError

from pigps.tasks.plugin import TaskDefinition, TaskFamily, TaskPlugin

GROUP = "pigps.tasks"
HOW_TO_ADD = "add one with an entry point in group 'pigps.tasks' (docs/own_task.md)"


def _entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


@cache
def _load(entry_name: str) -> TaskPlugin | TaskFamily:
    ep = _entry_points()[entry_name]
    loaded = ep.load()
    if not isinstance(loaded, TaskPlugin | TaskFamily):
        raise TypeError(
            f"entry point {entry_name} = {ep.value!r} of group {GROUP} is a "
            f"{type(loaded).__name__}, not a pigps TaskPlugin or TaskFamily"
        )
    if isinstance(loaded, TaskPlugin) and loaded.name != entry_name:
        raise TypeError(f"entry point {entry_name} names task {loaded.name!r}")
    return loaded


def installed() -> list[TaskPlugin | TaskFamily]:
    """Every installed task and task family, by name."""
    return [_load(name) for name in sorted(_entry_points())]


def known_names() -> list[str]:
    """The names `task_plugin` takes: tasks, and `PREFIX:<id>` for each family."""
    return [p.name if isinstance(p, TaskPlugin) else f"{p.prefix}:<id>" for p in installed()]


@cache
def task_plugin(name: str) -> TaskPlugin:
    """The installed task `name`; ValueError naming those installed if there is none."""
    prefix, sep, member = name.partition(":")
    entry = prefix if sep else name
    if entry not in _entry_points():
        raise ValueError(
            f"unknown task {name!r}; installed: {', '.join(known_names())}; {HOW_TO_ADD}"
        )
    loaded = _load(entry)
    if isinstance(loaded, TaskFamily):
        if not sep or not member:
            raise ValueError(f"{entry} is a family of tasks: name one as {entry}:<id>")
        plugin = loaded.make(member)
        if plugin.name != name:
            raise TypeError(f"family {entry} made task {plugin.name!r} for {name!r}")
        return plugin
    if sep:
        raise ValueError(f"unknown task {name!r}: {entry} is one task, not a family")
    return loaded


def read_options(task: str, options: Mapping | BaseModel) -> BaseModel:
    """Task `task`'s options, validated, every one left out at its default: two option
    sets that set up the same task compare equal. ValueError naming the task and the
    option on an unknown task, an unknown option or a bad value."""
    model = task_plugin(task).options
    if isinstance(options, model):
        return options
    if isinstance(options, BaseModel):
        options = options.model_dump()
    known = set(model.model_fields)
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"unknown {task} options {sorted(unknown)}; known: {sorted(known)}")
    try:
        return model.model_validate(dict(options))
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}, got {e['input']!r}"
            for e in exc.errors()
        )
        raise ValueError(f"{task} options: {problems}") from None


def task_definition(
    name: str, options: Mapping | BaseModel, initial_variance: float
) -> TaskDefinition:
    """Task `name` set up with `options` (validated by `read_options`); ValueError on an
    unknown task or a bad option."""
    return task_plugin(name).define(read_options(name, options), initial_variance)


def preset(name: str) -> dict:
    """A copy of the config tree `pigps train NAME` starts from."""
    import copy

    tree = copy.deepcopy(dict(task_plugin(name).preset))
    tree.setdefault("task", name)
    return tree


__all__ = [
    "GROUP",
    "TaskDefinition",
    "installed",
    "known_names",
    "preset",
    "read_options",
    "task_definition",
    "task_plugin",
]
