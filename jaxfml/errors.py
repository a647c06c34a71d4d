"""Every error jaxfml raises on purpose, in one place.

All but :class:`DivergenceError` are ``ValueError``s: something handed to jaxfml (an
argument, a config, a file) cannot be used. The command line reports any of them as one
line with exit status 2.
"""

from __future__ import annotations

from pathlib import Path


class ConfigError(ValueError):
    """A configuration or argument that jaxfml refuses before computing anything."""


class DatasetError(ValueError):
    """A data set that is missing, corrupted or made with another config."""


class CheckpointError(ValueError):
    """A model checkpoint or policy that is missing, corrupted or made with another config."""


class StateFileError(ValueError):
    """A saved flow state that is corrupted or belongs to another config or Re."""


class RunFileError(ValueError):
    """A stored closed-loop run or report that is unreadable, missing or was made with
    another setup (model, policy, controller settings, grid, Re, start phase)."""


class DivergenceError(RuntimeError):
    """The simulation produced NaN/inf or exceeded the CFL bound.

    Attributes:
      time: start time of the 0.1 interval in which it happened.
      saved: path of the last good state kept on disk, if any.
    """

    def __init__(self, message: str, time: float, saved: Path | None = None):
        super().__init__(message + (f"; last good state kept at {saved}" if saved else ""))
        self.message, self.time, self.saved = message, time, saved

    def __reduce__(self):
        # Rebuilt from its own fields (not from ``args``): a worker process hands it back
        # pickled (jaxfml.workers).
        return type(self), (self.message, self.time, self.saved)
