from .ensemble import ProbabilisticEnsemble
from .train import BootstrapBatches, EnsembleNLLLoss, evaluate, fit_ensemble, split_holdout

__all__ = ["ProbabilisticEnsemble", "EnsembleNLLLoss", "BootstrapBatches", "evaluate", "fit_ensemble", "split_holdout"]
