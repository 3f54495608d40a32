"""The old package-level names of a package whose ``__all__`` was cut: still found, with a DeprecationWarning."""
from __future__ import annotations

import importlib
import warnings
from typing import Callable, Mapping, Sequence

__all__ = ["moved_names"]


def moved_names(package: str, moved: Mapping[str, Sequence[str]]) -> Callable[[str], object]:
    """A module ``__getattr__`` for ``package`` that serves ``moved`` (``{submodule: names}``) with a warning.

    Examples:
        >>> import warnings
        >>> getter = moved_names("torchrl_aui.gates", {"calibrate": ["pooled_threshold"]})
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     getter("pooled_threshold").__name__, str(caught[0].message)
        ('pooled_threshold', "torchrl_aui.gates.pooled_threshold is not part of the package's API: import it from torchrl_aui.gates.calibrate")
    """
    where = {name: module for module, names in moved.items() for name in names}

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        warnings.warn(f"{package}.{name} is not part of the package's API: import it from {package}.{module}",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(f"{package}.{module}"), name)

    return __getattr__
