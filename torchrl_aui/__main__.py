"""``python -m torchrl_aui``: the ``torchrl-aui`` command."""
from .cli import main

main()
