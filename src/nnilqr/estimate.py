"""State estimation for the controller: an extended Kalman filter on the planar pose.

The controller must not chase GPS noise. Like a real stack, it fuses the vehicle's own
odometry (speed ``v``) and IMU yaw rate ``w`` (propagation) with GNSS position fixes and the
INS heading (updates) into a pose estimate ``z = (x, y, θ)``:

- predict (a rigid body whose tracked point slides sideways in turns, exact for constant
  ``v, w`` over ``dt`` to first order)::

      x += (v cos θ - b w sin θ) dt,   y += (v sin θ + b w cos θ) dt,   θ += w dt

  with process noise from the odometry's speed and yaw-rate noise (and a slip allowance).
  ``b`` (m) is the distance of the tracked point ahead of the point that does not slide
  sideways, so its lateral velocity is ``b w``: for a car whose GNSS/CoG point lies ``l_r``
  ahead of the rear axle, ``b = l_r`` (kinematic bicycle); for a skid-steer vehicle, minus the
  longitudinal offset of its instantaneous centre of rotation (the ICR model of skid-steer
  kinematics). ``b`` is unknown, so it is a fourth state (``FilterConfig.estimate_lever``),
  a slow random walk observed through the GNSS fixes whenever the vehicle turns. Without it
  (``b = 0``, a unicycle) a car tracked at its CoG drifts in every turn and the filter lags
  the fixes by a steady lateral bias: 0.5 m measured on the GEM at 8 m/s on a 30 m circle,
  which the controller then faithfully tracked;
- update with a GNSS fix ``(x, y)`` (only when a new fix arrived and it is finite) and with
  the INS heading (innovation wrapped to (−π, π]).

A GNSS/INS such as the VN-300 errs mostly by a slowly varying offset that no filter can
remove without another absolute reference; what the filter removes is the white part and the
sample-and-hold steps between fixes. The estimator is part of the controller, so its cost is
part of the step time. Measurements that are not finite are skipped and counted, never fused.

Shapes: pose ``[3]``, filter state ``[4]`` = ``(x, y, θ, b)`` (``[3]`` without the lever),
covariance ``[4, 4]`` (``[3, 3]``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


def wrap_angle(a: NDArray[np.float64] | float) -> NDArray[np.float64] | float:
    """Wrap angles to (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2 * np.pi)


@dataclass(frozen=True)
class FilterConfig:
    """Noise figures of the pose filter (standard deviations; docs/design.md's VN-300 estimates).

    Attributes:
        sigma_v: odometry speed noise, m/s.
        sigma_w: yaw-rate noise, rad/s.
        slip: extra lateral/longitudinal position process noise per metre travelled, m/√m.
        sigma_gps: GNSS position noise used in the update, m (white part plus some of the
            offset: a smaller value trusts GPS more). The default, 0.25, is a VN-300's; the
            simulation sets it to its receiver's total position sigma
            (``sim.SimConfig.pose_filter``), a fix's own sigma overrides it
            (:meth:`PoseFilter.update_gps`).
        sigma_heading: INS heading noise, rad (0.3° RMS).
        initial_sigma: initial (x, y, θ) standard deviation.
        estimate_lever: estimate the lateral lever ``b`` (module docstring); False: ``b = 0``.
        initial_lever_sigma: initial standard deviation of ``b``, m (unknown: about a
            wheelbase).
        sigma_lever_rate: random walk of ``b``, m/√s (slow: load and terrain change it).
        max_lever: ``|b|`` is clipped to this, m.
    """

    sigma_v: float = 0.05
    sigma_w: float = 0.02
    slip: float = 0.02
    sigma_gps: float = 0.25
    sigma_heading: float = np.deg2rad(0.3)
    initial_sigma: tuple[float, float, float] = (0.5, 0.5, 0.1)
    estimate_lever: bool = True
    initial_lever_sigma: float = 1.5
    sigma_lever_rate: float = 0.02
    max_lever: float = 5.0

    def __post_init__(self) -> None:
        for name in ("initial_lever_sigma", "max_lever"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"FilterConfig.{name} must be finite and > 0, got {val}")
        for name in (
            "sigma_v",
            "sigma_w",
            "slip",
            "sigma_gps",
            "sigma_heading",
            "sigma_lever_rate",
        ):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"FilterConfig.{name} must be finite and >= 0, got {val}")
        if self.sigma_gps == 0 or self.sigma_heading == 0:
            raise ValueError("FilterConfig: sigma_gps and sigma_heading must be > 0")
        if len(self.initial_sigma) != 3 or not all(
            np.isfinite(s) and s > 0 for s in self.initial_sigma
        ):
            raise ValueError(
                f"FilterConfig.initial_sigma must be 3 positive numbers, got {self.initial_sigma}"
            )


class PoseFilter:
    """Extended Kalman filter on ``(x, y, θ)`` and the lateral lever ``b``, with odometry
    propagation (module docstring).

    Attributes:
        state: the filter state ``[4]`` ``(x, y, θ, b)`` (``[3]`` without the lever).
        P: its covariance ``[4, 4]`` (``[3, 3]``).
        skipped: number of measurements skipped because they were not finite.
    """

    def __init__(self, config: FilterConfig = FilterConfig()) -> None:
        self.config = config
        self._n = 4 if config.estimate_lever else 3
        self.state = np.zeros(self._n)
        self.P = self._initial_covariance()
        self.skipped = 0
        self._initialised = False

    def _initial_covariance(self) -> NDArray[np.float64]:
        sig = list(self.config.initial_sigma)
        if self._n == 4:
            sig.append(self.config.initial_lever_sigma)
        return np.diag(np.square(sig))

    @property
    def z(self) -> NDArray[np.float64]:
        """The pose estimate ``(x, y, θ)`` ``[3]`` (a view of :attr:`state`)."""
        return self.state[:3]

    @property
    def lever(self) -> float:
        """The lateral lever ``b`` in m (0 when not estimated)."""
        return float(self.state[3]) if self._n == 4 else 0.0

    def reset(self, x: float, y: float, heading: float) -> None:
        """Start from a pose (for example the first GNSS/INS fix); the lever starts at 0."""
        pose = np.array([x, y, heading], dtype=np.float64)
        if not np.all(np.isfinite(pose)):
            raise ValueError(f"PoseFilter.reset: pose must be finite, got {pose}")
        self.state = np.zeros(self._n)
        self.state[:3] = pose
        self.state[2] = wrap_angle(self.state[2])
        self.P = self._initial_covariance()
        self.skipped = 0
        self._initialised = True

    @property
    def initialised(self) -> bool:
        """True once :meth:`reset` has set a pose."""
        return self._initialised

    def predict(self, v: float, w: float, dt: float) -> None:
        """Propagate with measured speed ``v`` and yaw rate ``w`` over ``dt`` seconds."""
        if not (np.isfinite(v) and np.isfinite(w)):
            self.skipped += 1
            v = 0.0 if not np.isfinite(v) else v
            w = 0.0 if not np.isfinite(w) else w
        c, n = self.config, self._n
        th = self.state[2]
        b = self.lever
        ct, st = np.cos(th), np.sin(th)
        step = np.zeros(n)
        step[:3] = [(v * ct - b * w * st) * dt, (v * st + b * w * ct) * dt, w * dt]
        F = np.eye(n)
        F[0, 2] = (-v * st - b * w * ct) * dt
        F[1, 2] = (v * ct - b * w * st) * dt
        G = np.zeros((n, 2))
        G[:3] = [[ct * dt, -b * st * dt], [st * dt, b * ct * dt], [0.0, dt]]
        q = np.zeros(n)
        q[:2] = c.slip**2 * abs(v) * dt
        if n == 4:
            F[0, 3] = -w * st * dt
            F[1, 3] = w * ct * dt
            q[3] = c.sigma_lever_rate**2 * dt
        self.state = self.state + step
        self.state[2] = wrap_angle(self.state[2])
        Q = G @ np.diag([c.sigma_v**2, c.sigma_w**2]) @ G.T + np.diag(q)
        self.P = F @ self.P @ F.T + Q

    def _update(
        self, innovation: NDArray[np.float64], H: NDArray[np.float64], R: NDArray[np.float64]
    ) -> None:
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.state = self.state + K @ innovation
        self.state[2] = wrap_angle(self.state[2])
        if self._n == 4:
            self.state[3] = np.clip(self.state[3], -self.config.max_lever, self.config.max_lever)
        I_KH = np.eye(self._n) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + K @ R @ K.T  # Joseph form: stays symmetric PD
        self.P = 0.5 * (self.P + self.P.T)

    def update_gps(self, x: float, y: float, sigma: float | None = None) -> bool:
        """Fuse a GNSS position fix; ``sigma`` (m per axis) is the fix's own standard deviation
        when its receiver reports one (finite and > 0), else ``config.sigma_gps`` is used.
        Returns False (and counts it) when the fix is not finite."""
        meas = np.array([x, y], dtype=np.float64)
        if not np.all(np.isfinite(meas)):
            self.skipped += 1
            return False
        H = np.zeros((2, self._n))
        H[0, 0] = H[1, 1] = 1.0
        own = sigma is not None and math.isfinite(sigma) and sigma > 0
        R = np.eye(2) * (float(sigma) if own else self.config.sigma_gps) ** 2
        self._update(meas - self.state[:2], H, R)
        return True

    def update_heading(self, heading: float) -> bool:
        """Fuse an INS heading. Returns False (and counts it) when it is not finite."""
        if not np.isfinite(heading):
            self.skipped += 1
            return False
        H = np.zeros((1, self._n))
        H[0, 2] = 1.0
        R = np.array([[self.config.sigma_heading**2]])
        self._update(np.array([wrap_angle(heading - self.state[2])]), H, R)
        return True
