"""torchrl_aui: Acting upon Imagination (gated replanning) for PETS on TorchRL."""
from . import gates, keys
from .factory import make_model, make_planner
from .gated import GatedPlanner
from .gates import make_gate
from .models import ProbabilisticEnsemble
from .planners import CEMPlanner, EnsembleModelEnv, ICEMPlanner, imagine
from .tasks import Preset, Task, get_task, list_tasks, make_env, register_task
from .training import train

__all__ = [
    "keys",
    "gates",
    "GatedPlanner",
    "make_model",
    "make_planner",
    "make_gate",
    "train",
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
