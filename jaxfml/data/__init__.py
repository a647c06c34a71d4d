"""Data stage: CFD responses of (C_D, C_L) to random piecewise-constant jet control."""

from jaxfml.data.config import DataConfig
from jaxfml.data.dataset import Dataset, DatasetError, load_dataset
from jaxfml.data.generate import generate

__all__ = ["DataConfig", "Dataset", "DatasetError", "generate", "load_dataset"]
