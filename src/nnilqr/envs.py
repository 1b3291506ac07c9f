"""Gymnasium environments around the simulated plants, so other tools can drive them.

``PlantEnv`` wraps any :class:`nnilqr.vehicles.base.Plant`: the action is the vehicle's
command (a ``Box`` over the spec's bounds), the observation the plant's true state
(``plant.state_names``), one step one control period. The default task rewards holding a target
speed, ``r = -(v - v_target)^2``; pass ``reward`` to set another.

Registered ids (``gymnasium.make``): ``nnilqr/Vehicle-v0`` (``vehicle=NAME`` or
``vehicle="PATH.toml"``, ``plant=``, ``terrain=``), and ``nnilqr/Gem-v0``, ``nnilqr/Warthog-v0``
for the paper's two vehicles.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nnilqr.vehicles.base import Plant

RewardFn = Callable[[NDArray[np.float64], NDArray[np.float64]], float]


class PlantEnv(gym.Env[NDArray[np.float64], NDArray[np.float64]]):
    """A plant as a gymnasium environment.

    Args:
        plant: the simulated vehicle.
        max_steps: episode length in control periods (truncation).
        v_target: target speed of the default reward, m/s.
        reward: ``reward(state [p], command [m]) -> float``; replaces the default.

    Observation ``[p]`` float64 (the plant's true state); action ``[m]`` float64 within the
    vehicle's command bounds. Commands outside the bounds are clipped by the plant and counted in
    ``info["clipped_commands"]``.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium's own convention)

    def __init__(
        self,
        plant: Plant,
        max_steps: int = 600,
        v_target: float = 2.0,
        reward: RewardFn | None = None,
    ) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if not np.isfinite(v_target):
            raise ValueError(f"v_target must be finite, got {v_target}")
        self.plant = plant
        self.max_steps = int(max_steps)
        self.v_target = float(v_target)
        self._reward = reward
        spec = plant.spec
        self.action_space = gym.spaces.Box(spec.lower_array, spec.upper_array, dtype=np.float64)
        p = len(plant.state_names)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(p,), dtype=np.float64)
        self._v_index = plant.state_names.index("v")
        self._steps = 0

    def _info(self) -> dict[str, Any]:
        return {
            "state_names": self.plant.state_names,
            "clipped_commands": self.plant.clipped_commands,
            "t": self._steps * self.plant.spec.dt,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Reset the plant (``options={"state": ...}`` sets its initial state)."""
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        state = None if options is None else options.get("state")
        obs = np.asarray(self.plant.reset(seed=seed, state=state), dtype=np.float64)
        self._steps = 0
        return obs, self._info()

    def step(
        self, action: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        """One control period; ``terminated`` when the state turns non-finite."""
        u = np.asarray(action, dtype=np.float64)
        obs = np.asarray(self.plant.step(u), dtype=np.float64)
        self._steps += 1
        finite = bool(np.all(np.isfinite(obs)))
        if self._reward is not None:
            r = float(self._reward(obs, u))
        else:
            r = -float((obs[self._v_index] - self.v_target) ** 2) if finite else -1e6
        if not finite:
            obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
        truncated = self._steps >= self.max_steps
        return obs, r, not finite, truncated, self._info()


def make_env(
    vehicle: str,
    plant: str | None = None,
    terrain: str | None = None,
    **kwargs: Any,
) -> PlantEnv:
    """``nnilqr/Vehicle-v0``: the plant of ``vehicle`` (a built-in name or a vehicle file
    ``PATH.toml``), with parameters from ``plant`` (a TOML, or a learned model ``.npz`` as the
    plant) on ``terrain``; other kwargs go to :class:`PlantEnv`."""
    from nnilqr import vehicles

    vdef = vehicles.get(vehicle)
    return PlantEnv(vdef.plant(plant, vdef.check_terrain(terrain))[0], **kwargs)


#: registered ids: a vehicle given by name or file, and the paper's two vehicles
_IDS: dict[str, dict[str, Any]] = {
    "nnilqr/Vehicle-v0": {},
    "nnilqr/Gem-v0": {"vehicle": "gem"},
    "nnilqr/Warthog-v0": {"vehicle": "warthog"},
}

for _id, _kw in _IDS.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=make_env, kwargs=_kw)
