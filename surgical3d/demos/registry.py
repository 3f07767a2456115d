"""The task registry: a task sets up its world (the task bodies placed in the drawn region),
makes its closed-loop scripted expert and its success monitor (which ``eval-policy`` uses too).
The tasks themselves live in :mod:`.peg` and :mod:`.bimanual`; :mod:`.tasks` registers them."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ..errors import RecipeError
from ..recipe import DemoConfig
from ..synth.records import Sample
from .episode import Episode
from .world import Arm, World


class Monitor(Protocol):
    """A task's success predicate, updated once per step."""

    success: bool
    subtasks: dict[str, bool]

    def update(self, world: World) -> None: ...


class Expert(Protocol):
    """A scripted expert: joint commands for the arms from the world now (closed loop)."""

    phase: str

    def act(self, world: World) -> dict[str, np.ndarray]: ...


@dataclass(frozen=True)
class Task:
    name: str
    description: str  # the LeRobot task string
    n_arms: int
    setup: Callable[[Sample, DemoConfig, str, list[Arm], np.random.Generator], tuple[World, dict[str, Any]]]
    expert: Callable[[Episode, DemoConfig], Expert]
    monitor: Callable[[Episode, DemoConfig], Monitor]
    phases: tuple[str, ...]


_TASKS: dict[str, Task] = {}


def register_task(task: Task) -> Task:
    if task.name in _TASKS:
        raise ValueError(f"task {task.name!r} is already registered")
    _TASKS[task.name] = task
    return task


def task_names() -> tuple[str, ...]:
    """Names of the registered tasks."""
    return tuple(sorted(_TASKS))


def get_task(name: str) -> Task:
    """The task of that name; RecipeError listing the known ones otherwise."""
    if name not in _TASKS:
        raise RecipeError("demo.task", name, f"unknown task (known: {list(task_names())})")
    return _TASKS[name]
