"""Scripted surgical demonstrations: kinematic da Vinci-like arms about a remote centre of
motion, task worlds with closed-loop experts, endoscope-centric relative actions, rendered per
step and written as LeRobot v3.0 datasets (issue 16).

``generate_demos(recipe, out)`` is the stage; ``run_episode`` runs one episode with any actor
(the expert, a policy); ``validate_demos`` / ``demos_info`` / ``write_demo_preview`` back the
``validate`` / ``info`` / ``preview`` commands.
"""

from .checks import demos_info, validate_demos
from .pipeline import check_demo_recipe, demo_features, generate_demos
from .preview import write_demo_preview
from .rollout import EpisodeResult, kinematic_offset, run_episode
from .tasks import get_task, task_names

__all__ = [
    "EpisodeResult",
    "check_demo_recipe",
    "demo_features",
    "demos_info",
    "generate_demos",
    "get_task",
    "kinematic_offset",
    "run_episode",
    "task_names",
    "validate_demos",
    "write_demo_preview",
]
