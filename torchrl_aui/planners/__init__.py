from .ensemble_planner import EnsemblePlannerBase
from .cem import CEMPlanner
from .icem import PLAN_ELITES, ICEMPlanner, colored_noise
from .imagine import Imagination, imagine
from .model_env import EnsembleModelEnv

__all__ = ["CEMPlanner", "EnsembleModelEnv", "EnsemblePlannerBase", "ICEMPlanner", "Imagination", "PLAN_ELITES",
           "colored_noise", "imagine"]
