"""Developed uncontrolled (C_D, C_L) histories: where control episodes start."""

from __future__ import annotations

import numpy as np

from jaxfml.cfd.config import CylinderConfig
from jaxfml.cfd.developed import developed_states


def uncontrolled_histories(cfd: CylinderConfig, reynolds, cache_dir="runs/cache",
                           length: int = 200, min_length: int = 60) -> np.ndarray:
    """The last ``length`` samples (every 0.1, u = 0) of each Re's spin-up to developed
    shedding (fewer if a spin-up is shorter, but at least ``min_length``),
    [len(reynolds), L, 2]; spun up and cached if missing."""
    _, hist, _ = developed_states(cfd, np.atleast_1d(reynolds), cache_dir=cache_dir)
    n = min(length, min(h.shape[0] for h in hist))
    if n < min_length:
        raise ValueError(f"spin-up histories hold only {n} samples, need {min_length}")
    return np.stack([h[-n:] for h in hist]).astype(np.float32)
