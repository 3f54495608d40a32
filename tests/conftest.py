"""Shared fixtures: single-threaded torch, fixed seeds, tiny hand-made models and a tiny task."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from point1d_task import TINY, TINY_ID, Point1D  # noqa: F401  (the tiny task, registered on import)

from torchrl_aui.models import ProbabilisticEnsemble
from torchrl_aui.training import train

torch.set_num_threads(1)

BATCH_SHAPES = [(), (1,), (3,)]

ROOT = Path(__file__).resolve().parents[1]


def load_script(folder: str, name: str):
    """The module of ``<repo>/<folder>/<name>.py`` (an example or a benchmark script)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class LinearDynamics(ProbabilisticEnsemble):
    """A noise-free "ensemble" whose every member predicts ``obs + dt * action``.

    Observation and action have the same size. With ``nan_above`` set, a
    transition whose first action component exceeds it yields a NaN state,
    and with ``inf_above`` a ``+inf`` state.
    """

    def __init__(self, dim: int, *, dt: float = 1.0, ensemble_size: int = 1,
                 nan_above: float | None = None, inf_above: float | None = None):
        super().__init__(dim, dim, ensemble_size=ensemble_size, hidden=1, num_layers=1)
        self.dt = dt
        self.nan_above = nan_above
        self.inf_above = inf_above

    def predict(self, obs, action):
        nxt = obs + self.dt * action
        if self.nan_above is not None:
            nxt = torch.where(action[..., :1] > self.nan_above, torch.full_like(nxt, float("nan")), nxt)
        if self.inf_above is not None:
            nxt = torch.where(action[..., :1] > self.inf_above, torch.full_like(nxt, float("inf")), nxt)
        return nxt, torch.zeros_like(nxt)


def pin_log_variance(model: ProbabilisticEnsemble, value: float = -40.0) -> ProbabilisticEnsemble:
    """Pins both log-variance bounds at ``value`` so that sampling adds (almost) no noise."""
    with torch.no_grad():
        model.max_logvar.fill_(value)
        model.min_logvar.fill_(value)
    return model


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(params=BATCH_SHAPES, ids=lambda s: f"batch{list(s)}")
def batch_shape(request) -> torch.Size:
    return torch.Size(request.param)


@pytest.fixture
def linear_dynamics():
    """Factory for :class:`LinearDynamics`."""
    return LinearDynamics


@pytest.fixture
def deterministic_ensemble():
    """Factory: a randomly initialised ensemble with (almost) zero predicted variance.

    Members keep their independent random weights, so they are distinguishable.
    """

    def make(obs_dim: int = 3, action_dim: int = 2, ensemble_size: int = 3, hidden: int = 16,
             num_layers: int = 2, **kwargs) -> ProbabilisticEnsemble:
        model = ProbabilisticEnsemble(obs_dim, action_dim, ensemble_size=ensemble_size, hidden=hidden,
                                      num_layers=num_layers, **kwargs)
        with torch.no_grad():
            for w in model.weights:
                w.mul_(4.0)
        return pin_log_variance(model)

    return make


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A checkpoint of the tiny task after one planner episode (one per test module)."""
    out = tmp_path_factory.mktemp("pretrained")
    train("test_point1d", "cpu", out_dir=out, episodes=1, seed=0, progress=False, logger=None)
    return str(out / "checkpoint.pt")


@pytest.fixture
def examples(monkeypatch):
    """``examples/`` on ``sys.path``, as when a script is run from its folder."""
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
