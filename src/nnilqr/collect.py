"""Simulated joystick driving: how the training logs of a simulated vehicle are made.

A person with a joystick does not drive white noise. They hold the stick, step it, ramp it,
wander smoothly, stop, reverse where the vehicle can, and sweep the whole envelope over an hour.
:func:`stick_signal` makes such a two-axis stick signal in ``[-1, 1]`` (axis 0 longitudinal,
axis 1 turning); each vehicle module maps stick positions to its own commands with its
``joystick_command(stick [2], state [p]) -> u [m]`` (the Warthog scales them to (v_cmd, ω_cmd);
the GEM turns them into throttle/brake and a steering-rate command that chases a target wheel
angle). :func:`drive` runs a plant under that signal and returns the true states, the
odometry-like measurements (true plus seeded noise) and the commands, at the vehicle's rate.

Shapes: ``T`` control steps, ``p`` plant states, ``m`` commands.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from rich.progress import Progress

from nnilqr.logs import CHANNELS, Log
from nnilqr.vehicles.base import Plant

JoystickMap = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


@dataclass(frozen=True)
class StickConfig:
    """How the simulated person moves the stick.

    Attributes:
        hold_s: (min, max) duration of one manoeuvre in seconds, drawn log-uniformly.
        p_hold: probability that a manoeuvre holds a new position after a step.
        p_ramp: probability that it ramps linearly to the new position.
        p_smooth: probability that it wanders smoothly (a low-passed random walk).
        p_zero: probability that the new position is exactly 0 (let go of the stick).
        p_reverse: probability that a longitudinal position is negative (reverse or brake).
        smooth_tau_s: time constant of the smooth wander, seconds.
        extremes: probability that a position is drawn at full deflection (±1), to cover the
            envelope's edges.
    """

    hold_s: tuple[float, float] = (0.5, 6.0)
    p_hold: float = 0.35
    p_ramp: float = 0.3
    p_smooth: float = 0.25
    p_zero: float = 0.1
    p_reverse: float = 0.2
    smooth_tau_s: float = 1.0
    extremes: float = 0.15

    def __post_init__(self) -> None:
        lo, hi = self.hold_s
        if not (0 < lo <= hi and np.isfinite(hi)):
            raise ValueError(f"hold_s must satisfy 0 < min <= max, got {self.hold_s}")
        for name in ("p_hold", "p_ramp", "p_smooth", "p_zero", "p_reverse", "extremes"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {p}")
        if self.p_hold + self.p_ramp + self.p_smooth > 1.0 + 1e-12:
            raise ValueError("p_hold + p_ramp + p_smooth must not exceed 1 (the rest are steps)")
        if not self.smooth_tau_s > 0:
            raise ValueError(f"smooth_tau_s must be positive, got {self.smooth_tau_s}")


def _draw_position(rng: np.random.Generator, cfg: StickConfig, signed: bool) -> float:
    if rng.random() < cfg.p_zero:
        return 0.0
    mag = 1.0 if rng.random() < cfg.extremes else float(rng.uniform(0.0, 1.0))
    if signed:
        return mag if rng.random() < 0.5 else -mag
    return -mag if rng.random() < cfg.p_reverse else mag


def stick_signal(
    n_steps: int, dt: float, seed: int, config: StickConfig = StickConfig()
) -> NDArray[np.float64]:
    """A joystick signal of ``n_steps`` samples at period ``dt``.

    Returns:
        ``[n_steps, 2]`` in ``[-1, 1]``: column 0 longitudinal (mostly forward, negative with
        ``p_reverse``), column 1 turning (symmetric). Deterministic for a seed.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    rng = np.random.default_rng(seed)
    out = np.zeros((n_steps, 2))
    for axis, signed in ((0, False), (1, True)):
        k, current = 0, 0.0
        lo, hi = np.log(config.hold_s[0]), np.log(config.hold_s[1])
        while k < n_steps:
            length = max(1, round(np.exp(rng.uniform(lo, hi)) / dt))
            end = min(n_steps, k + length)
            target = _draw_position(rng, config, signed)
            kind = rng.random()
            if kind < config.p_hold:
                seg = np.full(end - k, target)
            elif kind < config.p_hold + config.p_ramp:
                seg = np.linspace(current, target, end - k + 1)[1:]
            elif kind < config.p_hold + config.p_ramp + config.p_smooth:
                a = np.exp(-dt / config.smooth_tau_s)
                noise = rng.normal(0.0, 0.6 * np.sqrt(1 - a * a), end - k)
                seg = np.empty(end - k)
                level = current
                for i in range(end - k):
                    level = a * level + (1 - a) * target + noise[i]
                    seg[i] = level
            else:  # step: jump at once
                seg = np.full(end - k, target)
            out[k:end, axis] = np.clip(seg, -1.0, 1.0)
            current = float(out[end - 1, axis])
            k = end
    return out


@dataclass(frozen=True)
class OdometryNoise:
    """Seeded white measurement noise on named plant states (standard deviations).

    The defaults are estimates of wheel odometry with IMU yaw rate: speed 0.03 m/s, yaw rate
    0.02 rad/s, and the VN-300-like figures of docs/design.md for pose (a GNSS/INS gives the log's
    x, y, heading: 0.25 m is its slowly varying offset, taken here as white for training logs,
    where position does not enter the model).
    """

    sigma: dict[str, float] = field(
        default_factory=lambda: {
            "v": 0.03,
            "w": 0.02,
            "yaw_rate": 0.02,
            "steer_rate": 0.01,
            "steer": 0.002,
            "x": 0.25,
            "y": 0.25,
            "heading": 0.005,
        }
    )

    def __post_init__(self) -> None:
        for name, s in self.sigma.items():
            if not (np.isfinite(s) and s >= 0):
                raise ValueError(f"noise sigma for {name!r} must be finite and >= 0, got {s}")


@dataclass(frozen=True)
class DriveRecord:
    """What a joystick drive produced (all at the vehicle's rate).

    Attributes:
        t: time ``[T]`` s.
        true: true plant states ``[T, p]`` after each command (row k follows command k-1;
            row 0 is the initial state).
        measured: ``true`` plus odometry noise ``[T, p]``.
        commands: the commands applied at each row ``[T, m]`` (the last row's is applied after
            the log ends and kept for alignment).
        state_names: names of the ``p`` columns.
        control_names: names of the ``m`` columns.
        clipped_commands: commands the plant had to clip.
        dt: the control period, s.
    """

    t: NDArray[np.float64]
    true: NDArray[np.float64]
    measured: NDArray[np.float64]
    commands: NDArray[np.float64]
    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    clipped_commands: int
    dt: float


def drive(
    plant: Plant,
    joystick: JoystickMap,
    minutes: float,
    seed: int,
    *,
    stick: StickConfig = StickConfig(),
    noise: OdometryNoise = OdometryNoise(),
    progress: bool = True,
) -> DriveRecord:
    """Drive ``plant`` with a simulated joystick for ``minutes`` of simulated time.

    Args:
        plant: the simulated vehicle (reset here with ``seed``).
        joystick: the vehicle's ``joystick_command(stick [2], state [p]) -> u [m]``.
        minutes: simulated duration.
        seed: seeds the stick, the plant and the noise.
        stick: how the person moves the stick.
        noise: measurement noise added to the true states.
        progress: show a rich progress bar.

    Returns:
        A :class:`DriveRecord` with ``T = round(minutes * 60 / dt) + 1`` rows.
    """
    if not (np.isfinite(minutes) and minutes > 0):
        raise ValueError(f"minutes must be positive, got {minutes}")
    dt = plant.spec.dt
    n = round(minutes * 60.0 / dt)
    sticks = stick_signal(n, dt, seed, stick)
    state = np.asarray(plant.reset(seed=seed), dtype=np.float64)
    p, m = state.size, len(plant.spec.control_names)
    true = np.empty((n + 1, p))
    cmds = np.empty((n + 1, m))
    true[0] = state
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"driving {plant.spec.name} ({minutes:g} min)", total=n)
        for k in range(n):
            u = np.asarray(joystick(sticks[k], state), dtype=np.float64)
            cmds[k] = u
            state = np.asarray(plant.step(u), dtype=np.float64)
            true[k + 1] = state
            if k % 500 == 0:
                bar.update(task, completed=k)
        bar.update(task, completed=n)
    cmds[n] = cmds[n - 1] if n > 0 else plant.spec.safe_command
    rng = np.random.default_rng([seed, 1])
    sig = np.array([noise.sigma.get(name, 0.0) for name in plant.state_names])
    measured = true + rng.normal(size=true.shape) * sig
    return DriveRecord(
        t=np.arange(n + 1) * dt,
        true=true,
        measured=measured,
        commands=cmds,
        state_names=tuple(plant.state_names),
        control_names=tuple(plant.spec.control_names),
        clipped_commands=int(plant.clipped_commands),
        dt=float(dt),
    )


def record_to_log(
    rec: DriveRecord,
    channels: dict[str, str],
    *,
    source: str = "",
    meta: dict[str, object] | None = None,
) -> Log:
    """The drive as a :class:`nnilqr.logs.Log` in the real readers' channel names.

    Args:
        rec: the drive.
        channels: log channel <- plant state name (``VehicleDef.log_channels``),
            taken from the MEASURED states (with noise, as a real log would be); commands are
            added under their control names. ``heading`` is wrapped to (-π, π].
        source: provenance text.
        meta: extra metadata (vehicle, seed, plant parameters...); ``dt`` is set, since the
            log is uniform.

    Returns:
        A one-segment :class:`~nnilqr.logs.Log` of ``T`` rows at the vehicle's rate, ready for
        :func:`nnilqr.logs.to_dataset`.

    Raises:
        ValueError: a mapped plant state that the record does not have.
    """
    missing = [s for s in channels.values() if s not in rec.state_names]
    if missing:
        raise ValueError(f"record_to_log: the drive has no state(s) {missing} ({rec.state_names})")
    chans: dict[str, NDArray[np.float64]] = {}
    for name, state in channels.items():
        a = rec.measured[:, rec.state_names.index(state)]
        if name == "heading":
            a = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
        chans[name] = a
    for j, name in enumerate(rec.control_names):
        chans[name] = rec.commands[:, j]
    order = [c for c in CHANNELS if c in chans] + [c for c in chans if c not in CHANNELS]
    return Log(
        t=rec.t,
        channels={k: chans[k] for k in order},
        units={k: CHANNELS[k][0] if k in CHANNELS else "" for k in order},
        segment=np.zeros(rec.t.shape[0], dtype=np.int64),
        source=source,
        meta={**(meta or {}), "dt": rec.dt},
    )
