"""Task registry. Importing this package registers the built-in tasks."""
from .base import Preset, Task, get_task, list_tasks, make_env, register_task
from . import cartpole  # noqa: F401  (registers pets_cartpole)

__all__ = ["Preset", "Task", "get_task", "list_tasks", "make_env", "register_task"]
