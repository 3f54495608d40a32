"""Training the ensemble: Gaussian NLL loss, bootstrap batches, holdout metrics."""
from __future__ import annotations

from typing import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from .ensemble import ProbabilisticEnsemble

__all__ = ["EnsembleNLLLoss", "BootstrapBatches", "split_holdout", "evaluate", "fit_ensemble"]


def _gaussian_nll(mean, logvar, target) -> torch.Tensor:
    """Per-member PETS NLL (constant dropped): mean over batch and dims of ``(y - mu)^2 / var + log var``."""
    return (((mean - target) ** 2) * torch.exp(-logvar) + logvar).mean(dim=(-2, -1))


class EnsembleNLLLoss(LossModule):
    """Gaussian NLL of every member on its own bootstrap batch, plus the PETS regulariser.

    Reads observation, action and next observation from a ``[E, batch]``
    tensordict (member ``e`` trains on row ``e``) and returns ``loss_nll``
    (summed over members, as PETS) and ``loss_reg``, plus ``mse`` for logging.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = ProbabilisticEnsemble(2, 1, ensemble_size=3, hidden=8, num_layers=1)
        >>> loss = EnsembleNLLLoss(model)
        >>> td = TensorDict({"observation": torch.randn(3, 5, 2), "action": torch.randn(3, 5, 1),
        ...                  ("next", "observation"): torch.randn(3, 5, 2)}, [3, 5])
        >>> sorted(loss(td).keys())
        ['loss_nll', 'loss_reg', 'mse']
    """

    def __init__(
        self,
        model: ProbabilisticEnsemble,
        *,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = "action",
        next_observation_key: NestedKey = ("next", "observation"),
    ):
        super().__init__()
        self.model = model
        self.observation_key = observation_key
        self.action_key = action_key
        self.next_observation_key = next_observation_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get(self.observation_key)
        act = tensordict.get(self.action_key)
        nxt = tensordict.get(self.next_observation_key)
        target = self.model.targ_proc(obs, nxt)
        mean, logvar = self.model.raw(self.model.features(obs, act))
        nll = _gaussian_nll(mean, logvar, target)
        return TensorDict(
            {
                "loss_nll": nll.sum(),
                "loss_reg": self.model.regularizer(),
                "mse": ((mean - target) ** 2).mean().detach(),
            },
            batch_size=[],
        )


class BootstrapBatches:
    """Per-member bootstrap resampling of ``N`` transitions, shuffled every epoch.

    Member ``e`` trains on ``N`` indices drawn with replacement, fixed for one
    call of the trainer (as PETS); each epoch shuffles them and yields
    ``[E, batch_size]`` index tensors.
    """

    def __init__(self, n: int, ensemble_size: int, batch_size: int, *, generator=None, device=None):
        if n < 1:
            raise ValueError("cannot train on an empty dataset")
        self.n, self.E, self.batch_size = n, ensemble_size, batch_size
        self.generator = generator
        self.indices = torch.randint(n, (ensemble_size, n), generator=generator, device=device)

    def __len__(self) -> int:
        return -(-self.n // self.batch_size)

    def epoch(self) -> Iterator[torch.Tensor]:
        perm = torch.argsort(torch.rand(self.E, self.n, generator=self.generator, device=self.indices.device), dim=1)
        idx = self.indices.gather(1, perm)
        for start in range(0, self.n, self.batch_size):
            yield idx[:, start:start + self.batch_size]


def split_holdout(data: TensorDictBase, ratio: float, *, max_holdout: int = 5000, generator=None):
    """Random ``(train, holdout)`` split of a flat transition tensordict."""
    n = data.shape[0]
    n_hold = min(int(n * ratio), max_holdout) if ratio > 0 else 0
    perm = torch.randperm(n, generator=generator)
    return data[perm[n_hold:]], data[perm[:n_hold]]


@torch.no_grad()
def evaluate(model: ProbabilisticEnsemble, data: TensorDictBase) -> dict[str, float]:
    """Mean per-member NLL and MSE of ``model`` on a flat transition tensordict (all members see all rows)."""
    if data.shape[0] == 0:
        return {"nll": float("nan"), "mse": float("nan")}
    E = model.ensemble_size
    obs, act, nxt = data["observation"], data["action"], data["next", "observation"]
    target = model.targ_proc(obs, nxt)
    feat = model.features(obs, act).unsqueeze(0).expand(E, -1, -1)
    mean, logvar = model.raw(feat)
    nll = _gaussian_nll(mean, logvar, target.unsqueeze(0)).mean()
    mse = ((mean - target) ** 2).mean()
    return {"nll": float(nll), "mse": float(mse)}


def fit_ensemble(
    model: ProbabilisticEnsemble,
    data: TensorDictBase,
    *,
    epochs: int = 5,
    batch_size: int = 32,
    lr: float = 1e-3,
    optimizer: torch.optim.Optimizer | None = None,
    holdout_ratio: float = 0.0,
    generator=None,
) -> dict[str, float]:
    """Plain training loop (no collector): fits the normaliser and state bounds, then ``epochs`` bootstrap epochs.

    The online trainer runs the same steps through TorchRL's ``Trainer``; this
    function is for offline use and tests. Returns train/holdout NLL and MSE.
    """
    train, hold = split_holdout(data, holdout_ratio, generator=generator)
    model.fit_normaliser(model.features(train["observation"], train["action"]))
    model.fit_state_bounds(torch.cat([train["observation"], train["next", "observation"]]))
    loss_fn = EnsembleNLLLoss(model)
    opt = optimizer or torch.optim.Adam(model.parameters(), lr=lr)
    batches = BootstrapBatches(train.shape[0], model.ensemble_size, batch_size, generator=generator)
    for _ in range(epochs):
        for idx in batches.epoch():
            losses = loss_fn(train[idx])
            opt.zero_grad()
            (losses["loss_nll"] + losses["loss_reg"]).backward()
            opt.step()
    out = {f"train_{k}": v for k, v in evaluate(model, train).items()}
    out.update({f"holdout_{k}": v for k, v in evaluate(model, hold).items()})
    return out
