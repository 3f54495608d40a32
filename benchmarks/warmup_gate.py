"""A control for Spread online: PETS until the model has seen ``transitions`` transitions, then N-Skip(``n``).

Online, Spread (with a fixed ``tau``) replanned every step for the first
8 planner episodes on Reacher and 4-5 % of the steps late in training
(docs/results.md, "Spread online"). This gate spends compute on the same
schedule with no per-step choice, so a run of it tells how much of
Spread's online result is the schedule alone. Import it to register
``warmup``:

    PYTHONPATH=benchmarks torchrl-aui exp2 --import warmup_gate --task pets_reacher --preset large \\
        --episodes 30 --seeds 0 1 2 --gates warmup:n=24,transitions=1350 --out runs/exp2_reacher_warmup --workers 3

(docs/results.md, "Reacher: 3 seeds", has its result beside Spread's.)

``transitions=1350`` is the random episode and 8 planner episodes of 150
steps. The count comes from the data the trainer passes to
``on_model_update`` (the last ``refit_window`` transitions, 2000 by
default), so ``transitions`` must not exceed ``refit_window``. The count is
not saved in the checkpoint, so a run resumed after the switch may replan
every step for one episode.
"""
from __future__ import annotations

import numbers

import torch

from torchrl_aui.gates import NSkip, register_gate


class WarmupNSkip(NSkip):
    """Replans every step until a model fit has seen ``transitions`` transitions, then behaves as ``NSkip(n)``.

    Args:
        n: actions executed from a plan after the one chosen at the replan, once warm.
        transitions: model-fit data size from which on N-Skip applies.
    """

    @classmethod
    def label(cls, name, params):
        return f"WARMUP{params.get('transitions', 0)}-NSKIP{params.get('n', 0)}"

    def __init__(self, n: int, transitions: int):
        super().__init__(n)
        if isinstance(transitions, bool) or not isinstance(transitions, numbers.Integral) or transitions < 0:
            raise ValueError(f"WarmupNSkip: transitions must be an integer >= 0, got {transitions!r}")
        self.transitions = int(transitions)
        self.seen = 0

    def on_model_update(self, model, data) -> None:
        self.seen = max(self.seen, int(data.shape[0]))

    def trust(self, td, step):
        trusted, score = super().trust(td, step)
        if self.seen < self.transitions:
            trusted = torch.zeros_like(trusted)
        return trusted, score


register_gate("warmup", WarmupNSkip)
