from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .online import METRICS, RunResult, load_pretrained, train

__all__ = ["train", "load_pretrained", "RunResult", "METRICS", "CheckpointError", "load_checkpoint", "save_checkpoint"]
