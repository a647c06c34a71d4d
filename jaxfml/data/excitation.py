"""Excitation families: the control signals that drive the CFD while data is recorded.

The paper excites the flow with i.i.d. u_n ~ U[-1, 1] held for one interval of 0.1. Such a
signal never holds the jets in phase with the shedding for several periods, which is what
every good controller does, so a surrogate trained on it alone is blind where control
goes. A :class:`DataConfig` may instead draw each trajectory's family from a mixture:

* ``iid`` (the paper's): u_n ~ U[-1, 1].
* ``hold``: piecewise constant, levels ~ U[-1, 1] held for a random number of intervals
  (uniform on 1 .. hold_max / 0.1), so slow and quasi-steady forcing is seen.
* ``band``: Gaussian noise restricted (FFT mask) to frequencies in ``band`` (per time
  unit; shedding is at f = St ~ 0.16-0.24 for Re 100-1000), scaled to an RMS drawn from
  ``amplitude`` and clipped to [-1, 1].
* ``feedback``: a random opposition law with the controllers' action smoothing (eq. 4.9),
  u_n = 0.5 u_{n-1} + 0.5 clip(-g C_L(t_{n-d}) + sigma xi_n, -1, 1), gain g ~ U(``gain``),
  delay d ~ U{0 .. delay_max / 0.1} intervals (a phase lag of up to one period when
  delay_max is a shedding period), xi_n ~ N(0, 1) i.i.d., sigma = ``noise``.
* ``optimal``: the replay of a recorded forcing u* (``signal``, e.g. the open-loop optimum
  of :mod:`jaxfml.control.optimal` through the CFD), u_n = clip(a u*_{n mod L} +
  sigma xi_n, -1, 1) with a ~ U(``amplitude``) and sigma = ``noise``, so the data see the
  flow where the best forcing takes it. The forcing is part of the config (and its key),
  never a path to a file that could change.

Every family is one instance of the closed-loop law of :class:`Signal`,
u_n = s u_{n-1} + (1 - s) clip(o_n - g C_L(t_{n-d}), -1, 1); open-loop families have
s = g = 0 and u_n = o_n. All draws come from the trajectory's own key (fold_in(seed, j)),
so trajectory j is the same whatever the chunking.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from typing import NamedTuple

import jax
import numpy as np

from jaxfml.cfd.config import QOI_DT
from jaxfml.errors import ConfigError

KINDS = ("iid", "hold", "band", "feedback", "optimal")
FEEDBACK_SMOOTHING = 0.5
"""s of the feedback family: the PPO action smoothing u_n = 0.5 u_{n-1} + 0.5 a_n."""


@dataclasses.dataclass(frozen=True)
class Excitation:
    """One family of a mixture and its weight (the mixture's weights are normalised).

    Attributes:
      kind: one of :data:`KINDS`.
      weight: relative frequency of the family in the mixture (> 0).
      hold_max: longest hold of ``hold``, time units (a multiple of 0.1, >= 0.1).
      band: (f_lo, f_hi) of ``band``, per time unit, 0 <= f_lo < f_hi <= 5 (Nyquist).
      amplitude: (lo, hi) range of the RMS of ``band`` before clipping, and of the scale
        a of ``optimal``.
      gain: (lo, hi) range of the feedback gain g on -C_L.
      delay_max: longest feedback delay, time units (a multiple of 0.1).
      noise: sigma of the exploration noise of ``feedback`` and ``optimal``.
      signal: the recorded forcing u* [L] of ``optimal`` (values in [-1, 1]); empty for
        every other kind.
    """

    kind: str = "iid"
    weight: float = 1.0
    hold_max: float = 5.0
    band: tuple[float, float] = (0.1, 0.4)
    amplitude: tuple[float, float] = (0.3, 1.0)
    gain: tuple[float, float] = (0.0, 2.0)
    delay_max: float = 6.0
    noise: float = 0.2
    signal: tuple[float, ...] = ()

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ConfigError(f"excitation kind must be one of {KINDS}, got {self.kind!r}")
        nums = (self.weight, self.hold_max, *self.band, *self.amplitude, *self.gain,
                self.delay_max, self.noise)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in nums):
            raise ConfigError(f"excitation {self.kind!r}: parameters must be finite numbers")
        if self.weight <= 0:
            raise ConfigError(f"excitation {self.kind!r}: weight must be > 0")
        for name in ("hold_max", "delay_max"):
            v = getattr(self, name)
            if v < 0 or abs(round(v / QOI_DT) * QOI_DT - v) > 1e-9:
                raise ConfigError(f"excitation {name} must be a multiple of {QOI_DT} >= 0, "
                                  f"got {v}")
        if self.hold_max < QOI_DT:
            raise ConfigError(f"excitation hold_max must be >= {QOI_DT}")
        f_lo, f_hi = self.band
        if not 0.0 <= f_lo < f_hi <= 0.5 / QOI_DT:
            raise ConfigError(f"excitation band must satisfy 0 <= lo < hi <= {0.5 / QOI_DT}, "
                              f"got {self.band}")
        for name in ("amplitude", "gain"):
            lo, hi = getattr(self, name)
            if lo > hi or (name == "amplitude" and lo <= 0):
                raise ConfigError(f"excitation {name} must be a range lo <= hi"
                                  + (" with lo > 0" if name == "amplitude" else "")
                                  + f", got {(lo, hi)}")
        if self.noise < 0:
            raise ConfigError("excitation noise must be >= 0")
        if (self.kind == "optimal") != bool(self.signal):
            raise ConfigError("excitation signal is required by kind 'optimal' and only by it")
        if not all(isinstance(v, float) and math.isfinite(v) and abs(v) <= 1.0
                   for v in self.signal):
            raise ConfigError("excitation signal must be a tuple of finite floats in [-1, 1]")

    @property
    def label(self) -> str:
        """``<kind><weight>``, with the forcing's digest for ``optimal`` (folder names)."""
        tag = f"{self.kind}{self.weight:g}"
        if self.signal:
            raw = np.asarray(self.signal, np.float64).tobytes()
            tag += "h" + hashlib.sha256(raw).hexdigest()[:6]
        return tag

    @property
    def n_delay(self) -> int:
        return int(round(self.delay_max / QOI_DT))

    def to_dict(self) -> dict:
        """Every field; ``signal`` only for ``optimal``, so that the keys of data sets made
        before it existed stay the same."""
        d = dataclasses.asdict(self)
        if not self.signal:
            del d["signal"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Excitation":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


PAPER = (Excitation("iid"),)
"""The paper's excitation: i.i.d. U[-1, 1] alone."""


def parse_mixture(text: str, forcings=()) -> tuple[Excitation, ...]:
    """``"iid:0.4,hold:0.2,band:0.2,feedback:0.2"`` -> a mixture with default parameters
    (a bare kind has weight 1).

    Args:
      forcings: the recorded forcings [L_i] an ``optimal`` item replays; the item's weight
        is shared equally among them (one family per forcing).
    """
    out = []
    for item in filter(None, (s.strip() for s in text.split(","))):
        kind, _, weight = item.partition(":")
        try:
            w = float(weight) if weight else 1.0
        except ValueError as exc:
            raise ConfigError(f"bad excitation weight in {item!r}") from exc
        if kind.strip() != "optimal":
            out.append(Excitation(kind.strip(), w))
            continue
        if not len(forcings):
            raise ConfigError("excitation 'optimal' needs a recorded forcing to replay "
                              "(--optimal-from)")
        out += [Excitation("optimal", w / len(forcings), signal=tuple(
            float(v) for v in np.asarray(f, np.float32))) for f in forcings]
    if not out:
        raise ConfigError(f"empty excitation mixture {text!r}")
    return tuple(out)


class Signal(NamedTuple):
    """The closed-loop law of one trajectory, u_n = smooth u_{n-1} +
    (1 - smooth) clip(offset_n - gain C_L(t_{n - delay}), -1, 1).

    Attributes:
      offset: [N] float32 open-loop part o_n (the whole signal of open-loop families).
      gain: g (0 for open-loop families).
      delay: d, intervals.
      smooth: s (0 for open-loop families).
    """

    offset: np.ndarray
    gain: float
    delay: int
    smooth: float

    @property
    def open_loop(self) -> bool:
        return self.gain == 0.0 and self.smooth == 0.0


def _band_noise(key, n: int, band: tuple[float, float]) -> np.ndarray:
    """Unit-RMS Gaussian noise [n] with its spectrum zero outside ``band``."""
    white = np.asarray(jax.random.normal(key, (n,)), np.float64)
    freq = np.fft.rfftfreq(n, QOI_DT)
    spec = np.fft.rfft(white) * ((freq >= band[0]) & (freq <= band[1]))
    x = np.fft.irfft(spec, n)
    return x / max(float(np.sqrt(np.mean(x**2))), 1e-12)


def _hold_signal(key, n: int, hold_max: float) -> np.ndarray:
    """Piecewise-constant levels ~ U[-1, 1] held for U{1 .. hold_max / 0.1} intervals."""
    len_key, level_key = jax.random.split(key)
    kmax = int(round(hold_max / QOI_DT))
    holds = np.asarray(jax.random.randint(len_key, (n,), 1, kmax + 1))
    levels = np.asarray(jax.random.uniform(level_key, (n,), minval=-1.0, maxval=1.0))
    return np.repeat(levels, holds)[:n]


def draw(mixture: tuple[Excitation, ...], key, n: int) -> tuple[str, Signal]:
    """A trajectory's family and signal of ``n`` intervals from its control key.

    With the paper's mixture the signal is ``uniform(key, (n,), -1, 1)``, the draw of the
    first release, so data sets made before mixtures existed are reproduced.
    """
    if len(mixture) == 1 and mixture[0].kind == "iid":
        exc = mixture[0]
    else:
        pick_key, key = jax.random.split(jax.random.fold_in(key, 1))
        w = np.array([e.weight for e in mixture], np.float64)
        u = float(jax.random.uniform(pick_key, ()))
        exc = mixture[min(int(np.searchsorted(np.cumsum(w / w.sum()), u, side="right")),
                          len(mixture) - 1)]
    if exc.kind == "iid":
        off = np.asarray(jax.random.uniform(key, (n,), minval=-1.0, maxval=1.0))
        return exc.kind, Signal(off.astype(np.float32), 0.0, 0, 0.0)
    if exc.kind == "hold":
        return exc.kind, Signal(_hold_signal(key, n, exc.hold_max).astype(np.float32),
                                0.0, 0, 0.0)
    noise_key, amp_key, gain_key, delay_key = jax.random.split(key, 4)
    if exc.kind == "optimal":
        scale = float(jax.random.uniform(amp_key, (), minval=exc.amplitude[0],
                                         maxval=exc.amplitude[1]))
        replay = np.resize(np.asarray(exc.signal, np.float64), n)
        off = np.clip(scale * replay + exc.noise * np.asarray(jax.random.normal(noise_key, (n,))),
                      -1.0, 1.0)
        return exc.kind, Signal(off.astype(np.float32), 0.0, 0, 0.0)
    if exc.kind == "band":
        rms = float(jax.random.uniform(amp_key, (), minval=exc.amplitude[0],
                                       maxval=exc.amplitude[1]))
        off = np.clip(rms * _band_noise(noise_key, n, exc.band), -1.0, 1.0)
        return exc.kind, Signal(off.astype(np.float32), 0.0, 0, 0.0)
    gain = float(jax.random.uniform(gain_key, (), minval=exc.gain[0], maxval=exc.gain[1]))
    delay = int(jax.random.randint(delay_key, (), 0, exc.n_delay + 1))
    off = exc.noise * np.asarray(jax.random.normal(noise_key, (n,)))
    return exc.kind, Signal(off.astype(np.float32), gain, delay, FEEDBACK_SMOOTHING)


def max_delay(mixture: tuple[Excitation, ...]) -> int:
    """Longest feedback delay of a mixture, intervals (the C_L history a run must keep)."""
    return max([e.n_delay for e in mixture if e.kind == "feedback"], default=0)
