"""Task registry. Importing this package registers the built-in tasks."""
from .task import Preset, Task, get_task, list_tasks, make_env, register_task
from . import cartpole  # noqa: F401  (registers pets_cartpole)
from . import reacher, pusher, halfcheetah  # noqa: F401  (PETS tasks)
from . import adapters  # noqa: F401  (stock gymnasium and dm_control tasks)

__all__ = ["Preset", "Task", "get_task", "list_tasks", "make_env", "register_task"]
