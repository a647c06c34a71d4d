"""Configuration of a training data set (paper section 3.2)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers

from jaxfml.cfd.config import QOI_DT, CylinderConfig
from jaxfml.data.excitation import PAPER, Excitation
from jaxfml.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """N_sim trajectories of T_sim, each under a control signal drawn from a mixture of
    excitation families (default: the paper's i.i.d. U[-1, 1] held for each 0.1).

    Attributes:
      cfd: solver config.
      re_range: (lo, hi); lo == hi is a fixed Re (FML-1), else Re in [lo, hi] drawn per
        trajectory (FML-2), each from its own developed state.
      re_tilt: the density of the drawn Re rises linearly from 1 at lo to 1 + re_tilt at
        hi (0: Re ~ U(lo, hi), the paper's), so the faster, less regular shedding at the
        top of the range gets more trajectories.
      n_sim: number of trajectories.
      t_sim: controlled duration of each trajectory (N_step = t_sim / 0.1).
      seed: root seed; trajectory j uses fold_in(seed, j), so any chunking gives the
        same data.
      chunk: trajectories simulated together (one vmapped batch, one file).
      phase_window: each trajectory first runs uncontrolled for a random 0..phase_window
        time units, so that trajectories sharing a developed state start at different
        shedding phases.
      re_quantum: sampled Re are rounded to this step so developed states can be cached
        and shared (0 disables rounding).
      spin_up_t_min, spin_up_t_max: bounds of the sudden-start spin-up to developed
        shedding (:func:`jaxfml.cfd.developed.spin_up`).
      excitation: the mixture of :class:`jaxfml.data.excitation.Excitation` families each
        trajectory's signal is drawn from.
    """

    cfd: CylinderConfig
    re_range: tuple[float, float] = (300.0, 300.0)
    re_tilt: float = 0.0
    n_sim: int = 16
    t_sim: float = 40.0
    seed: int = 0
    chunk: int = 8
    phase_window: float = 6.0
    re_quantum: float = 0.01
    spin_up_t_min: float = 60.0
    spin_up_t_max: float = 400.0
    excitation: tuple[Excitation, ...] = PAPER

    def __post_init__(self):
        lo, hi = self.re_range
        if not (self.cfd.re_min <= lo <= hi <= self.cfd.re_max):
            raise ConfigError(f"re_range {self.re_range} outside the solver's "
                              f"[{self.cfd.re_min:g}, {self.cfd.re_max:g}]")
        for name in ("n_sim", "chunk", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral):
                raise ConfigError(f"{name} must be an integer, got {v!r}")
        if self.n_sim < 1 or self.chunk < 1 or self.seed < 0:
            raise ConfigError("n_sim and chunk must be >= 1, seed >= 0")
        for name in ("t_sim", "phase_window", "re_quantum", "spin_up_t_min", "spin_up_t_max",
                     "re_tilt"):
            if not math.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ConfigError(f"{name} must be finite and >= 0, got {getattr(self, name)}")
        if self.t_sim < 1.0 or abs(round(self.t_sim / QOI_DT) * QOI_DT - self.t_sim) > 1e-9:
            raise ConfigError(f"t_sim must be a multiple of {QOI_DT} and >= 1, got {self.t_sim}")
        if not (isinstance(self.excitation, tuple) and self.excitation
                and all(isinstance(e, Excitation) for e in self.excitation)):
            raise ConfigError("excitation must be a non-empty tuple of Excitation, got "
                              f"{self.excitation!r}")
        if self.re_tilt > 0 and lo == hi:
            raise ConfigError(f"re_tilt {self.re_tilt} needs a range of Re, got re_range "
                              f"{self.re_range}")
        if self.spin_up_t_min > self.spin_up_t_max:
            raise ConfigError(f"spin_up_t_min {self.spin_up_t_min} > spin_up_t_max "
                              f"{self.spin_up_t_max}")

    def draw_re(self, u: float) -> float:
        """The Re of a uniform draw ``u`` in [0, 1] (inverse of the tilted CDF:
        F(x) = (x + a x^2 / 2) / (1 + a / 2) on x = (Re - lo) / (hi - lo), a = re_tilt)."""
        lo, hi = self.re_range
        a = self.re_tilt
        x = u if a == 0 else (math.sqrt(1.0 + 2.0 * a * u * (1.0 + 0.5 * a)) - 1.0) / a
        return lo + (hi - lo) * x

    @property
    def n_step(self) -> int:
        return int(round(self.t_sim / QOI_DT))

    @property
    def n_phase(self) -> int:
        return int(round(self.phase_window / QOI_DT))

    @property
    def n_chunks(self) -> int:
        return -(-self.n_sim // self.chunk)

    def to_dict(self) -> dict:
        """Every field; the excitation only when it is not the paper's and ``re_tilt`` only
        when it is not 0, so that data sets made before either existed keep their keys."""
        d = dataclasses.asdict(self)
        d["cfd"] = self.cfd.to_dict()
        if self.re_tilt == 0:
            del d["re_tilt"]
        if self.excitation == PAPER:
            del d["excitation"]
        else:
            d["excitation"] = [e.to_dict() for e in self.excitation]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "DataConfig":
        d = dict(d)
        d["cfd"] = CylinderConfig.from_dict(d["cfd"])
        d["re_range"] = tuple(d["re_range"])
        d["excitation"] = tuple(Excitation.from_dict(e) for e in d["excitation"]) \
            if "excitation" in d else PAPER
        return cls(**d)

    def key(self) -> str:
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:12]

    def family_key(self) -> str:
        """Key of everything but ``n_sim``: trajectory j is the same in every data set of
        one family, so a data set can be extended with more trajectories."""
        d = self.to_dict()
        d.pop("n_sim")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]
