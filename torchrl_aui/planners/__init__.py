from .cem import CEMPlanner
from .imagine import Imagination, imagine
from .model_env import EnsembleModelEnv

__all__ = ["CEMPlanner", "EnsembleModelEnv", "Imagination", "imagine"]
