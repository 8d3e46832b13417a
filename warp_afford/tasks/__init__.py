"""Task registry: one short file per task declaring start state, reward and success."""

from __future__ import annotations

import dataclasses

from .base import Task, TaskView, distance_reward
from .close_door import TASK as CLOSE_DOOR
from .open_door import TASK as OPEN_DOOR
from .pull_drawer import TASK as PULL_DRAWER
from .push_drawer import TASK as PUSH_DRAWER

TASKS: dict[str, Task] = {t.name: t for t in (CLOSE_DOOR, OPEN_DOOR, PUSH_DRAWER, PULL_DRAWER)}


def get_task(name: str, **overrides) -> Task:
    """The task called ``name`` with dataclass fields overridden (e.g. success_fraction=0.75)."""
    if name not in TASKS:
        raise ValueError(f"Unknown task {name!r}; available tasks: {', '.join(sorted(TASKS))}")
    task = TASKS[name]
    fields = {f.name for f in dataclasses.fields(Task)}
    bad = set(overrides) - fields
    if bad:
        raise ValueError(f"Unknown option(s) {sorted(bad)} for task {name!r}; task options: {sorted(fields)}")
    return dataclasses.replace(task, **overrides)  # Task.__post_init__ checks the values


__all__ = ["TASKS", "Task", "TaskView", "distance_reward", "get_task"]
