"""torchrl_aui: Acting upon Imagination (gated replanning) for PETS on TorchRL."""
from . import keys
from .models import ProbabilisticEnsemble
from .planners import CEMPlanner, EnsembleModelEnv, imagine
from .tasks import Preset, Task, get_task, list_tasks, make_env, register_task

__all__ = [
    "keys",
    "ProbabilisticEnsemble",
    "CEMPlanner",
    "EnsembleModelEnv",
    "imagine",
    "Preset",
    "Task",
    "get_task",
    "list_tasks",
    "make_env",
    "register_task",
]
__version__ = "0.1.0"
