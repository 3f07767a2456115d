"""Tasks by name (:mod:`.registry`): each sets up its world (the task bodies placed in the
drawn region), gives a closed-loop scripted expert (a waypoint state machine over jaw poses) and
a success monitor, which ``eval-policy`` uses too. Importing this module registers them all:

- ``peg_pickup`` (:mod:`.peg`, the paper's peg pick-up);
- ``suture_grasp_loop`` and ``retract_and_cut`` (:mod:`.bimanual`, knot tying and dissection).
"""

from __future__ import annotations

from . import bimanual, peg
from .registry import Expert, Monitor, Task, get_task, register_task, task_names

__all__ = ["Expert", "Monitor", "Task", "bimanual", "get_task", "peg", "register_task", "task_names"]
