"""The default model pre/post-processing of observations, shared by tasks and models.

A task overrides them (``Task.obs_preproc``, ``targ_proc``, ``obs_postproc``)
when its model should see other features or predict another target; the
ensemble falls back to them. They live below both layers so that neither
imports the other.
"""
from __future__ import annotations

import torch

__all__ = ["add_delta", "delta_target", "identity"]


def delta_target(obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Default training target: the state delta."""
    return next_obs - obs


def add_delta(obs: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
    """Default post-processing: next state = state + predicted delta."""
    return obs + pred


def identity(obs: torch.Tensor) -> torch.Tensor:
    """Default pre-processing: the observation itself."""
    return obs
