"""The learned tactile models (depth, in-hand displacement, grasp wrench) and their training.

``inputs`` (the pad geometry and the array pre-processing, no torch), ``networks`` (the three
torch networks and their configs), ``models`` (the weight files and ``TactileModels``, the
three together), ``training`` (``tacgraph train-tactile``) and ``plain`` (the JSON form of the
dataclasses the files store). This package's ``__init__`` imports no torch: the weights'
location is known without it.
"""

from pathlib import Path

#: Where the shipped weights live (package data).
WEIGHTS_DIR = Path(__file__).with_name("weights")
#: The model files, by model kind.
WEIGHT_FILES = {"depth": "depth.pt", "displacement": "displacement.pt", "wrench": "wrench.pt"}


def shipped_weights_present(folder: Path = WEIGHTS_DIR) -> bool:
    """True where every model file is in ``folder`` (the shipped weights by default)."""
    return all((folder / name).is_file() for name in WEIGHT_FILES.values())
