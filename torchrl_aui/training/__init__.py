from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .online import METRICS, RunResult, train

__all__ = ["train", "RunResult", "METRICS", "CheckpointError", "load_checkpoint", "save_checkpoint"]
