"""What every vehicle module shares: its specification and the plant interface.

A vehicle module (``gem.py``, ``warthog.py``) exposes a :class:`VehicleSpec` named ``SPEC``
(state and control names, units, bounds, rate), a plant class that satisfies :class:`Plant`,
and, in later issues, a tracking-problem builder and default cost weights.

Shapes: a control ``u`` is ``[m]`` with ``m = len(spec.control_names)``; a plant's true state is
``[p]`` with ``p = len(plant.state_names)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class VehicleSpec:
    """Names, units, command bounds and control period of one vehicle.

    Attributes:
        name: short name used on the command line (``"gem"``, ``"warthog"``).
        dt: control period in seconds (GEM 1/30, Warthog 1/20).
        state_names: the learned model's state, e.g. ``("v", "w")``.
        state_units: units of ``state_names``, same length.
        control_names: the commands, e.g. ``("v_cmd", "w_cmd")``.
        control_units: units of ``control_names``, same length.
        lower: lower command bounds ``[m]``.
        upper: upper command bounds ``[m]``.
        safe_command: the command that brings the vehicle to rest (brake, zero velocity) ``[m]``.
        stop_rates: during a safe stop, the largest change per second of each command on its
            way to ``safe_command`` ``[m]`` (the actuators' rate limits: ramp the brake, ease
            a velocity command down); None: step to ``safe_command`` at once.
    """

    name: str
    dt: float
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    control_names: tuple[str, ...]
    control_units: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    safe_command: tuple[float, ...]
    stop_rates: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"VehicleSpec {self.name!r}: dt must be positive, got {self.dt}")
        if len(self.state_names) != len(self.state_units):
            raise ValueError(
                f"VehicleSpec {self.name!r}: state_names and state_units differ in length"
            )
        m = len(self.control_names)
        for field in ("control_units", "lower", "upper", "safe_command"):
            if len(getattr(self, field)) != m:
                raise ValueError(
                    f"VehicleSpec {self.name!r}: {field} has {len(getattr(self, field))} entries, "
                    f"control_names has {m}"
                )
        lo, hi, safe = (np.asarray(a, float) for a in (self.lower, self.upper, self.safe_command))
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"VehicleSpec {self.name!r}: bounds must be finite")
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"VehicleSpec {self.name!r}: lower > upper for {self.control_names[i]!r} "
                f"({lo[i]} > {hi[i]})"
            )
        if np.any(safe < lo) or np.any(safe > hi):
            raise ValueError(f"VehicleSpec {self.name!r}: safe_command lies outside the bounds")
        if self.stop_rates is not None:
            rates = np.asarray(self.stop_rates, dtype=float)
            if rates.shape != (m,) or not np.all(rates > 0):
                raise ValueError(
                    f"VehicleSpec {self.name!r}: stop_rates must be {m} positive numbers "
                    f"(or None), got {self.stop_rates}"
                )

    @functools.cached_property
    def lower_array(self) -> NDArray[np.float64]:
        """Lower bounds as an array ``[m]`` (read-only, built once)."""
        return _frozen_array(self.lower)

    @functools.cached_property
    def upper_array(self) -> NDArray[np.float64]:
        """Upper bounds as an array ``[m]`` (read-only, built once)."""
        return _frozen_array(self.upper)


def _frozen_array(values: Any) -> NDArray[np.float64]:
    out = np.array(values, dtype=np.float64)
    out.flags.writeable = False
    return out


def check_field(obj: Any, name: str, strict: bool = True) -> None:
    """Raise a ValueError naming ``type(obj).name`` unless ``obj.name`` is a finite number,
    ``> 0`` (``strict``) or ``>= 0``: the check of the vehicles' parameter dataclasses."""
    v = getattr(obj, name)
    ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or (v <= 0 if strict else v < 0):
        rel = "> 0" if strict else ">= 0"
        raise ValueError(f"{type(obj).__name__}.{name} must be finite and {rel}, got {v!r}")


def safe_stop_command(u_last: ArrayLike, spec: VehicleSpec) -> NDArray[np.float64]:
    """One control period of a safe stop: move ``u_last [m]`` toward ``spec.safe_command``.

    Each command changes by at most ``spec.stop_rates * spec.dt`` (at once when the spec has
    no rates). A non-finite ``u_last`` entry is taken as already safe. Returns ``[m]``, finite
    and within bounds.
    """
    safe = np.asarray(spec.safe_command, dtype=np.float64)
    last = np.asarray(u_last, dtype=np.float64)
    if last.shape != safe.shape:
        raise ValueError(f"{spec.name}: u_last must have shape {safe.shape}, got {last.shape}")
    last = np.where(np.isfinite(last), last, safe)
    if spec.stop_rates is None:
        out = safe.copy()
    else:
        step = np.asarray(spec.stop_rates, dtype=np.float64) * spec.dt
        out = last + np.clip(safe - last, -step, step)
    return np.clip(out, spec.lower_array, spec.upper_array)


def sanitize_command(u: ArrayLike, spec: VehicleSpec) -> tuple[NDArray[np.float64], bool]:
    """Make a command safe to integrate: non-finite entries take the safe command, then clip.

    Args:
        u: the requested command ``[m]``.
        spec: the vehicle whose bounds apply.

    Returns:
        ``(u_safe [m], changed)`` where ``changed`` is True when any entry was non-finite or out
        of bounds (plants count these).

    Raises:
        ValueError: when ``u`` does not have shape ``[m]``.
    """
    arr = np.asarray(u, dtype=np.float64)
    m = len(spec.control_names)
    if arr.shape != (m,):
        raise ValueError(
            f"{spec.name}: command must have shape ({m},) for {spec.control_names}, got {arr.shape}"
        )
    values = arr.tolist()  # floats: a per-element check costs less than ufuncs at this size
    if all(map(math.isfinite, values)):
        clipped = np.minimum(np.maximum(arr, spec.lower_array), spec.upper_array)
        return clipped, clipped.tolist() != values
    finite = np.isfinite(arr)
    safe = np.where(finite, arr, np.asarray(spec.safe_command, dtype=np.float64))
    return np.clip(safe, spec.lower_array, spec.upper_array), True


@runtime_checkable
class Plant(Protocol):
    """A simulated vehicle: the ground truth that every closed-loop result rests on.

    Implementations are deterministic for a seed, count the commands they had to clip
    (``clipped_commands``) and never integrate a non-finite or out-of-bound command.
    """

    spec: VehicleSpec
    #: names of the entries of the true-state vector returned by reset/step ``[p]``
    state_names: tuple[str, ...]
    #: number of commands that were non-finite or out of bounds since the last reset
    clipped_commands: int

    def reset(self, seed: int | None = None, state: ArrayLike | None = None) -> NDArray[np.float64]:
        """Reset to ``state`` (by ``state_names``; None: at rest at the origin). Returns ``[p]``."""
        ...

    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """Advance one control period ``spec.dt`` under command ``u [m]``. Returns ``[p]``."""
        ...


def learned_model_step(model: Any, spec: VehicleSpec) -> tuple[Any, Any]:
    """The learned model as the tracking problems' ``model_step`` and its ``model_params``.

    Args:
        model: a :class:`nnilqr.dynamics.MLPModel`.
        spec: the vehicle it must model (its state and control names).

    Returns:
        ``(model_step, model_params)`` with ``model_step(xm [n], u [m], model_params) ->
        xm_next [n]`` a pure function (a :class:`~nnilqr.dynamics.MLPStep`) and
        ``model_params = (weights, normalizer)`` (the weights travel in the solver's params,
        so a retrained model of the same shape does not recompile).

    Raises:
        ValueError: the model's states or commands are not the vehicle's, or it steps at
            another rate (a model of one step predicts nothing about another), or its stored
            units are not the vehicle's (a model predicts in the units it learned).
    """
    from nnilqr.dynamics import MLPStep

    if tuple(model.state_names) != spec.state_names or tuple(model.control_names) != (
        spec.control_names
    ):
        raise ValueError(
            f"{spec.name}: the model maps {tuple(model.state_names)} x "
            f"{tuple(model.control_names)}; the vehicle needs {spec.state_names} x "
            f"{spec.control_names}"
        )
    if not math.isclose(float(model.dt), spec.dt, rel_tol=1e-6):
        raise ValueError(
            f"{spec.name}: the model steps {model.dt:g} s ({1 / model.dt:g} Hz), the vehicle "
            f"{spec.dt:g} s ({1 / spec.dt:g} Hz): train a model at the vehicle's rate"
        )
    for what, have, need, names in (
        ("states", model.state_units, spec.state_units, spec.state_names),
        ("commands", model.control_units, spec.control_units, spec.control_names),
    ):
        odd = [
            f"{n} in {a} (the vehicle's: {b})"
            for n, a, b in zip(names, have, need, strict=False)
            if a and a != b
        ]
        if odd:
            raise ValueError(
                f"{spec.name}: the model's {what} are in other units than the vehicle's: "
                f"{', '.join(odd)}; a model predicts in the units it was trained in: train it "
                f"on logs in the vehicle's units (a vehicle file's [log] converts them)"
            )
    return MLPStep(model.activation), (model.weights, model.normalizer)
