"""torchrl_aui: Acting upon Imagination (gated replanning) for PETS on TorchRL."""
from . import gates, keys
from .gated import GatedPlanner
from .models import ProbabilisticEnsemble
from .planners import CEMPlanner, EnsembleModelEnv, ICEMPlanner, imagine
from .tasks import Preset, Task, get_task, list_tasks, make_env, register_task

__all__ = [
    "keys",
    "gates",
    "GatedPlanner",
    "ProbabilisticEnsemble",
    "CEMPlanner",
    "ICEMPlanner",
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
