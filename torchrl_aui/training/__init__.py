from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .hooks import (
    Checkpointing, EpisodeMetrics, EpisodeSeeding, EpisodeVideo, GateRefresh, ModelFit, RunContext, RunHook,
    StoreTransitions,
)
from .online import METRICS, RunResult, load_pretrained, train

__all__ = [
    "train", "load_pretrained", "RunResult", "METRICS", "CheckpointError", "load_checkpoint", "save_checkpoint",
    "RunContext", "RunHook", "ModelFit", "StoreTransitions", "EpisodeSeeding", "EpisodeMetrics", "Checkpointing",
    "GateRefresh", "EpisodeVideo",
]
