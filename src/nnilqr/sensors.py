"""A VectorNav VN-300-like GNSS/INS sensor: what the vehicle "sees" of its own pose and speed.

The paper's vehicles localize with a VN-300 (dual-antenna GNSS-aided INS), quoted at 20-30 cm.
Its position error is modelled as it behaves (docs/design.md, "Sensors, estimation and what the
metrics measure"): mostly a slowly varying offset plus a little white noise, with fresh fixes
only at the receiver's rate.

Model, per horizontal axis (x and y independent), at the k-th position fix taken at time t_k:

    b_k = φ_k b_{k-1} + σ_b sqrt(1 - φ_k²) w_k,     φ_k = exp(-(t_k - t_{k-1}) / τ_b)
    x_meas = x_true(t_k) + b_k + σ_w e_k,            w_k, e_k ~ N(0, 1) independent

i.e. a first-order Gauss-Markov offset ``b`` discretised exactly for any fix spacing (the
stationary standard deviation is σ_b whatever the spacing, the autocorrelation is
exp(-|Δt| / τ_b)), started in its stationary distribution, plus white noise σ_w. Between fixes
the position is held (sample-and-hold at the caller's rate). Heading and speed are the INS
solution, available at every call: heading = true + N(0, σ_θ²) wrapped to (-π, π], speed =
true + N(0, σ_v²).

Defaults are ESTIMATES, not datasheet values: σ_b = 0.25 m (the VN-300's quoted 20-30 cm),
τ_b = 30 s (GNSS multipath/atmospheric errors wander over tens of seconds), σ_w = 0.03 m,
σ_θ = 0.3° (the VN-300's dual-antenna heading figure), σ_v = 0.05 m/s, fix rate 5 Hz (the GEM
log holds each GPS fix for about 6 rows at 30 Hz, see ../shared/data/README.md).

Options, all seeded: latency of ``latency_steps`` calls (the whole measurement is delayed; the
first ``latency_steps`` outputs are empty), and position dropouts as a two-state (Gilbert)
chain over fix slots: an outage starts at a fix with probability ``dropout_prob`` and lasts a
geometric number of fixes with mean ``dropout_burst``. During an outage, and before the first
fix, the position is NaN and ``valid`` is False; heading and speed stay available.

Random streams: three independent generators spawned from the seed (position, INS, dropouts),
so turning dropouts or latency on never changes the noise of the measurements that remain.

This module uses numpy only and imports nothing of nnilqr (sim.py and tracks.py use it).
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["Gps", "GpsConfig", "Measurement", "wrap_angle"]


def wrap_angle(a: float) -> float:
    """Wrap an angle (rad) to (-π, π]."""
    w = math.remainder(a, 2.0 * math.pi)  # in [-π, π]
    return math.pi if w == -math.pi else w


def _real(val: object) -> bool:
    """True for a finite real number (not a bool)."""
    return isinstance(val, numbers.Real) and not isinstance(val, bool) and math.isfinite(val)


@dataclass(frozen=True)
class GpsConfig:
    """Parameters of the GNSS/INS model (module docstring); defaults are estimates.

    Attributes:
        offset_sigma: m, stationary standard deviation of the Gauss-Markov position offset on
            each horizontal axis. Default 0.25 (VN-300: 20-30 cm).
        offset_tau: s, correlation time of the offset. Default 30 (estimate: tens of seconds).
        white_sigma: m, white position noise per axis on each fix. Default 0.03.
        heading_sigma: rad, white heading noise. Default 0.3° (VN-300 dual-antenna heading).
        speed_sigma: m/s, white speed noise. Default 0.05 (estimate).
        fix_rate: Hz, rate of fresh position fixes; None: a fix at every call. Default 5.0.
        latency_steps: calls by which every output is delayed. Default 0.
        dropout_prob: probability that a position outage starts at a fix. Default 0.
        dropout_burst: mean outage length in fixes (>= 1, geometric). Default 1.
    """

    offset_sigma: float = 0.25
    offset_tau: float = 30.0
    white_sigma: float = 0.03
    heading_sigma: float = math.radians(0.3)
    speed_sigma: float = 0.05
    fix_rate: float | None = 5.0
    latency_steps: int = 0
    dropout_prob: float = 0.0
    dropout_burst: float = 1.0

    def __post_init__(self) -> None:
        for name in ("offset_sigma", "white_sigma", "heading_sigma", "speed_sigma"):
            if not _real(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(
                    f"GpsConfig: {name} must be finite and >= 0, got {getattr(self, name)!r}"
                )
        if not _real(self.offset_tau) or self.offset_tau <= 0:
            raise ValueError(
                f"GpsConfig: offset_tau must be finite and > 0 s, got {self.offset_tau!r}"
            )
        if self.fix_rate is not None and (not _real(self.fix_rate) or self.fix_rate <= 0):
            raise ValueError(
                f"GpsConfig: fix_rate must be None or finite and > 0 Hz, got {self.fix_rate!r}"
            )
        if isinstance(self.latency_steps, bool) or not isinstance(
            self.latency_steps, numbers.Integral
        ):
            raise ValueError(f"GpsConfig: latency_steps must be an int, got {self.latency_steps!r}")
        if self.latency_steps < 0:
            raise ValueError(f"GpsConfig: latency_steps must be >= 0, got {self.latency_steps}")
        if not _real(self.dropout_prob) or not 0.0 <= self.dropout_prob < 1.0:
            raise ValueError(
                f"GpsConfig: dropout_prob must lie in [0, 1), got {self.dropout_prob!r}"
            )
        if not _real(self.dropout_burst) or self.dropout_burst < 1.0:
            raise ValueError(
                f"GpsConfig: dropout_burst must be finite and >= 1 fix, got {self.dropout_burst!r}"
            )

    @property
    def position_sigma(self) -> float:
        """Total position standard deviation per axis, sqrt(σ_b² + σ_w²) (m)."""
        return math.hypot(self.offset_sigma, self.white_sigma)


@dataclass(frozen=True)
class Measurement:
    """One sensor output.

    Attributes:
        x, y: m, measured position (the held fix); NaN before the first fix and in outages.
        heading: rad in (-π, π], measured heading; NaN only before the first output.
        v: m/s, measured speed; NaN only before the first output.
        valid: True when ``x, y`` hold a fix (fresh or held between fixes).
        t_fix: s, time of the true state the held position fix was taken from; NaN before the
            first fix. With latency this lags the caller's time by ``latency_steps`` calls.
        t: s, time of the true state behind heading and speed (NaN before the first output).
    """

    x: float
    y: float
    heading: float
    v: float
    valid: bool
    t_fix: float
    t: float


_EMPTY = Measurement(math.nan, math.nan, math.nan, math.nan, False, math.nan, math.nan)


class Gps:
    """Stateful, seeded sampler of :class:`GpsConfig`'s model.

    Call :meth:`reset` then :meth:`measure` once per control step with non-decreasing times.

    Args:
        config: the sensor parameters.
        seed: seed for :meth:`reset` (called at construction).
    """

    def __init__(self, config: GpsConfig | None = None, seed: int | None = 0) -> None:
        self.config = GpsConfig() if config is None else config
        if not isinstance(self.config, GpsConfig):
            raise ValueError(f"Gps: config must be a GpsConfig, got {type(self.config).__name__}")
        self.reset(seed)

    def reset(self, seed: int | None = 0) -> None:
        """Restart the sensor: new random streams from ``seed``, no fix yet, empty delay line."""
        pos, ins, drop = np.random.default_rng(seed).spawn(3)
        self._rng_pos, self._rng_ins, self._rng_drop = pos, ins, drop
        self._offset = self._rng_pos.normal(0.0, 1.0, size=2) * self.config.offset_sigma
        self._t_first: float | None = None
        self._t_prev: float | None = None
        self._t_offset: float | None = None  # time the offset was last propagated to
        self._slots = 0  # fix slots consumed
        self._outage = False
        self._held: tuple[float, float, float] | None = None  # (x, y, t_fix)
        self._last_fix_time: float | None = None
        self._line: deque[Measurement] = deque()

    @property
    def offset(self) -> np.ndarray:
        """Current Gauss-Markov position offset ``[2]`` (m), for diagnostics and tests."""
        return self._offset.copy()

    def _fix_due(self, t: float) -> bool:
        rate = self.config.fix_rate
        if rate is None:
            return True
        assert self._t_first is not None
        due = math.floor((t - self._t_first) * rate + 1e-9) + 1  # slots due by time t
        if due > self._slots:
            self._slots = due
            return True
        return False

    def _take_fix(self, t: float, x: float, y: float) -> None:
        cfg = self.config
        if self._t_offset is not None:
            phi = math.exp(-(t - self._t_offset) / cfg.offset_tau)
            w = self._rng_pos.normal(0.0, 1.0, size=2)
            self._offset = phi * self._offset + cfg.offset_sigma * math.sqrt(1 - phi * phi) * w
        self._t_offset = t
        e = self._rng_pos.normal(0.0, 1.0, size=2) * cfg.white_sigma
        r = float(self._rng_drop.random())
        if self._outage:
            self._outage = r >= 1.0 / cfg.dropout_burst
        else:
            self._outage = r < cfg.dropout_prob
        if self._outage:
            self._held = None
        else:
            self._held = (x + float(self._offset[0] + e[0]), y + float(self._offset[1] + e[1]), t)

    def measure(self, t: float, x: float, y: float, heading: float, v: float) -> Measurement:
        """Measure the true state at time ``t``.

        Args:
            t: s, time of the true state; non-decreasing over calls.
            x, y: m, true position; heading: rad; v: m/s (all finite scalars).

        Returns:
            The :class:`Measurement` of this call (or, with latency, of ``latency_steps`` calls
            ago; an empty one while the delay line fills).

        Raises:
            ValueError: a non-finite input, or ``t`` earlier than the previous call's.
        """
        vals = {"t": t, "x": x, "y": y, "heading": heading, "v": v}
        bad = [k for k, val in vals.items() if not math.isfinite(val)]
        if bad:
            raise ValueError(f"Gps.measure: non-finite input {bad} at t={t}")
        t = float(t)
        if self._t_prev is not None and t < self._t_prev:
            raise ValueError(f"Gps.measure: time went backwards ({t} < {self._t_prev})")
        if self._t_first is None:
            self._t_first = t
        self._t_prev = t
        if self._fix_due(t):
            self._take_fix(t, float(x), float(y))
        n = self._rng_ins.normal(0.0, 1.0, size=2)
        cfg = self.config
        hd = wrap_angle(float(heading) + cfg.heading_sigma * float(n[0]))
        sp = float(v) + cfg.speed_sigma * float(n[1])
        if self._held is None:
            t_fix = math.nan if self._last_fix_time is None else self._last_fix_time
            m = Measurement(math.nan, math.nan, hd, sp, False, t_fix, t)
        else:
            self._last_fix_time = self._held[2]
            m = Measurement(self._held[0], self._held[1], hd, sp, True, self._held[2], t)
        self._line.append(m)
        if len(self._line) > cfg.latency_steps:
            return self._line.popleft()
        return _EMPTY
