"""Clearpath Warthog: a MuJoCo skid-steer plant, its parameters and its calibration to real logs.

The plant is the ground truth that the learned model and the controller never see inside. It is
a multi-body MuJoCo model: a chassis on a free joint and four wheels on hinge joints, the two
wheels of a side coupled as by the real robot's side drive, each side driven by a motor whose
torque comes from a low-level velocity servo evaluated at every physics substep:

    (v_cmd, ω_cmd) --accel. limits--> (v_sp, ω_sp) --> side set points (v_sp ∓ ω_sp·b/2)/r
        --> PI servo per side --> torque clipped to the motor's torque-speed curve and current
        limit --> MuJoCo joint torque.

Skid and slip are not scripted: they come from the contact friction (sliding, torsional and
rolling, per terrain) resisting the wheels' scrub while the robot turns, and from the torque the
motors can give. The real robot turns far less than commanded (median ω/ω_cmd ≈ 0.3 in the
TAMU log) and saturates near 4 m/s; the calibrated defaults reproduce that (see ``calibrate``).

Calibration (held-out 10 s windows, open-loop replay from the logged state; RMSE v m/s, ω rad/s):

    log (held-out part)                     plant (calibrated)   first-order lag
    TAMU paired log, last 30 % (45 win.)    0.138, 0.215         0.110, 0.223
    RELLIS rellis_train_gps1 grass, 40 %    0.187, 0.223         0.386, 0.327
    DRIVE asphalt slip windows (2 s, 75)    0.473, 0.319         0.464, 0.218

The TAMU fit (sliding, torsional, max_torque, max_yaw_accel) and the RELLIS grass fit (sliding)
are the defaults. DRIVE's asphalt windows are aggressive 2 s steps where the ICP speed is about
0.72 of the wheel speed; the fit pushed sliding friction to its bound and neither model meets
0.3 m/s there, so those values were not adopted.

Shapes: a command ``u`` is ``[2]`` = (v_cmd m/s, ω_cmd rad/s); the plant's true state is ``[p]``
in :data:`PLANT_STATE_NAMES` order; logs are ``[T, 2]``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import tomli_w
from numpy.typing import ArrayLike, NDArray

from nnilqr.vehicles.base import Plant, VehicleSpec, check_field, sanitize_command
from nnilqr.vehicles.calibration import (
    CalibrationJob,
    CalibrationReport,
    CalibrationResult,
    replay_windows,
)
from nnilqr.vehicles.definition import VehicleDef
from nnilqr.vehicles.tracking import (
    ModelStep,
    TrackingProblem,
    TrackingWeights,
    unicycle_problem,
)

SPEC = VehicleSpec(
    name="warthog",
    dt=0.05,
    state_names=("v", "w"),
    state_units=("m/s", "rad/s"),
    control_names=("v_cmd", "w_cmd"),
    control_units=("m/s", "rad/s"),
    lower=(-4.5, -math.pi),
    upper=(4.5, math.pi),
    safe_command=(0.0, 0.0),
    stop_rates=(2.0, 5.0),
)
"""Warthog specification: 20 Hz, |v_cmd| ≤ 4.5 m/s, |ω_cmd| ≤ 180 deg/s (joystick).
A safe stop eases v_cmd down at 2 m/s² and ω_cmd at 5 rad/s², the low-level controller's
acceleration limits."""

#: MPC horizon, steps (2 s at 20 Hz)
DEFAULT_HORIZON = 40
#: channels of a simulated log (``collect.record_to_log``): log channel <- plant state
LOG_CHANNELS: dict[str, str] = {"v": "v", "w": "w", "x": "x", "y": "y", "heading": "heading"}

#: entries of the plant's true state ``[p]``: pose in the world frame (heading wrapped to
#: (-π, π]), body-frame forward/lateral velocity, yaw rate, left/right side wheel speeds.
PLANT_STATE_NAMES: tuple[str, ...] = (
    "x",
    "y",
    "heading",
    "v",
    "w",
    "v_lat",
    "wheel_left",
    "wheel_right",
)
PLANT_STATE_UNITS: tuple[str, ...] = ("m", "m", "rad", "m/s", "rad/s", "m/s", "rad/s", "rad/s")

TERRAINS: tuple[str, ...] = ("asphalt", "grass", "gravel", "sand")


@dataclass(frozen=True)
class TerrainFriction:
    """Contact friction of the wheels on one ground (MuJoCo ``condim=6`` coefficients).

    Attributes:
        name: terrain name.
        sliding: tangential Coulomb coefficient (-).
        torsional: torsional (scrub) coefficient, a length (m): resisting moment about the contact
            normal per newton of load; it stands for the tire's contact patch and lugs.
        rolling: rolling-resistance coefficient, a length (m): resisting moment about the wheel
            axle per newton of load.
    """

    name: str
    sliding: float
    torsional: float
    rolling: float

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("TerrainFriction: name must not be empty")
        for f in ("sliding", "torsional", "rolling"):
            val = getattr(self, f)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"TerrainFriction {self.name!r}: {f} must be >= 0, got {val}")
        if self.sliding <= 0:
            raise ValueError(f"TerrainFriction {self.name!r}: sliding must be > 0")


# Friction per terrain. Calibrated [T]/[R] by ``calibrate`` (Nelder-Mead, 10 s windows):
#   asphalt: sliding and torsional fitted to the TAMU paired log (warthog_dynamics_data 2019-09-20;
#     its ground is not recorded, paved campus assumed), rolling an estimate;
#   grass: sliding fitted to RELLIS env_ranger__rellis_train_gps1 (rows taken 0.060 s apart and
#     resampled to 0.05 s), torsional and rolling estimates;
#   gravel, sand: estimates (loose gravel 0.6, dry sand 0.45 sliding; more rolling resistance).
# A fit to DRIVE's asphalt slip windows drove sliding to its 0.2 bound (ICP speed is ~0.72 of the
# wheel speed there): not adopted; see "Calibration" in the module docstring.
DEFAULT_TERRAINS: tuple[TerrainFriction, ...] = (
    TerrainFriction("asphalt", sliding=0.76, torsional=0.042, rolling=0.010),
    TerrainFriction("grass", sliding=0.46, torsional=0.14, rolling=0.025),
    TerrainFriction("gravel", sliding=0.6, torsional=0.10, rolling=0.030),
    TerrainFriction("sand", sliding=0.45, torsional=0.08, rolling=0.060),
)


@dataclass(frozen=True)
class WarthogParams:
    """One documented parameter set of the Warthog plant.

    Sources: [C] Clearpath Warthog datasheet (280 kg, 1.52 x 1.38 x 0.83 m, 18 km/h);
    [D] DRIVE's calibration (norlab-ulaval, input_space_data: radius 0.3 m, baseline 1.08 m);
    [T] fitted to the TAMU paired log by :func:`calibrate`; [E] estimate.

    Attributes:
        mass: total mass, kg [C].
        wheel_radius: m [D].
        track: distance between left and right wheel contacts ("baseline"), m [D].
        wheelbase: distance between front and rear axles, m [E: 1.52 m length - 0.6 m tire].
        chassis_length, chassis_width, chassis_height: box that sets the chassis inertia, m
            [C, height E].
        com_height: chassis centre of mass above the wheel axles, m [E].
        wheel_mass: each of four wheels with tire and hub, kg [E].
        wheel_armature: reflected motor and gearbox inertia at each wheel axle, kg m² [E: rotor
            ~3e-3 kg m² through a ~30:1 reduction; it also damps the servo's stick-slip].
        max_accel: low-level limit on the rate of the linear set point, m/s² [E; matches the
            TAMU log's 0 -> 2 m/s in about 1 s].
        max_yaw_accel: low-level limit on the rate of the yaw-rate set point, rad/s² [T: 4.98].
        kp: proportional gain of each side's wheel-speed servo, N m per rad/s [E].
        ki: integral gain, N m per rad [E].
        stall_torque: torque of one side's drive at zero speed and full voltage, N m at the
            wheels [E].
        no_load_speed: wheel speed where the drive's torque reaches zero, rad/s [T: the TAMU log
            saturates near 4 m/s -> about 4.1 / 0.3].
        max_torque: current limit of one side's drive, N m at the wheels [T: 812].
        physics_dt: MuJoCo timestep, s; must divide the control period 0.05 s [E: stable at
            0.005 s with implicitfast].
        terrains: friction per terrain, see :class:`TerrainFriction`.
    """

    mass: float = 280.0
    wheel_radius: float = 0.3
    track: float = 1.08
    wheelbase: float = 0.92
    chassis_length: float = 1.52
    chassis_width: float = 1.38
    chassis_height: float = 0.5
    com_height: float = 0.1
    wheel_mass: float = 12.0
    wheel_armature: float = 3.0
    max_accel: float = 2.0
    max_yaw_accel: float = 5.0
    kp: float = 150.0
    ki: float = 600.0
    stall_torque: float = 1200.0
    no_load_speed: float = 13.8
    max_torque: float = 810.0
    physics_dt: float = 0.005
    terrains: tuple[TerrainFriction, ...] = field(default=DEFAULT_TERRAINS)

    def __post_init__(self) -> None:
        positive = (
            "mass",
            "wheel_radius",
            "track",
            "wheelbase",
            "chassis_length",
            "chassis_width",
            "chassis_height",
            "wheel_mass",
            "max_accel",
            "max_yaw_accel",
            "stall_torque",
            "no_load_speed",
            "max_torque",
            "physics_dt",
        )
        for name in positive:
            val = getattr(self, name)
            if not (isinstance(val, int | float) and np.isfinite(val) and val > 0):
                raise ValueError(f"WarthogParams: {name} must be a positive number, got {val!r}")
        for name in ("com_height", "wheel_armature", "kp", "ki"):
            val = getattr(self, name)
            if not (isinstance(val, int | float) and np.isfinite(val) and val >= 0):
                raise ValueError(f"WarthogParams: {name} must be >= 0, got {val!r}")
        if 4 * self.wheel_mass >= self.mass:
            raise ValueError(
                f"WarthogParams: 4 * wheel_mass ({4 * self.wheel_mass}) must be < mass "
                f"({self.mass})"
            )
        if self.kp == 0 and self.ki == 0:
            raise ValueError("WarthogParams: kp and ki cannot both be 0 (no wheel-speed servo)")
        n_sub = SPEC.dt / self.physics_dt
        if abs(n_sub - round(n_sub)) > 1e-9 or round(n_sub) < 1:
            raise ValueError(
                f"WarthogParams: physics_dt ({self.physics_dt}) must divide the control period "
                f"{SPEC.dt} s"
            )
        if self.physics_dt > 0.01:
            raise ValueError(
                f"WarthogParams: physics_dt ({self.physics_dt}) above 0.01 s is not stable"
            )
        if 2 * self.wheel_radius >= self.wheelbase:
            raise ValueError(
                f"WarthogParams: wheels overlap: 2 * wheel_radius ({2 * self.wheel_radius}) must "
                f"be < wheelbase ({self.wheelbase})"
            )
        if not self.terrains:
            raise ValueError("WarthogParams: terrains must not be empty")
        names = [t.name for t in self.terrains]
        if len(set(names)) != len(names):
            raise ValueError(f"WarthogParams: terrain names repeat: {names}")
        for t in self.terrains:
            if not isinstance(t, TerrainFriction):
                raise ValueError(f"WarthogParams: terrains must be TerrainFriction, got {t!r}")

    @property
    def substeps(self) -> int:
        """Physics substeps per control period."""
        return round(SPEC.dt / self.physics_dt)

    def friction(self, terrain: str) -> TerrainFriction:
        """Friction of ``terrain``; ValueError naming the known terrains when absent."""
        for t in self.terrains:
            if t.name == terrain:
                return t
        raise ValueError(
            f"WarthogParams: unknown terrain {terrain!r}; known: {[t.name for t in self.terrains]}"
        )

    def with_values(self, terrain: str, values: Mapping[str, float]) -> WarthogParams:
        """Copy with ``values`` replaced; names ``sliding``/``torsional``/``rolling`` (or
        ``terrain.sliding`` ...) change ``terrain``'s friction, other names top-level fields."""
        top: dict[str, float] = {}
        fr: dict[str, float] = {}
        for key, val in values.items():
            k = key.removeprefix("terrain.")
            if k in ("sliding", "torsional", "rolling"):
                fr[k] = float(val)
            elif k in _FLOAT_FIELDS:
                top[k] = float(val)
            else:
                raise ValueError(f"WarthogParams: unknown parameter {key!r}")
        terrains = self.terrains
        if fr:
            old = self.friction(terrain)
            new = dataclasses.replace(old, **fr)
            terrains = tuple(new if t.name == terrain else t for t in self.terrains)
        return dataclasses.replace(self, terrains=terrains, **top)

    def value(self, terrain: str, key: str) -> float:
        """Value of parameter ``key`` (as in :meth:`with_values`) for ``terrain``."""
        k = key.removeprefix("terrain.")
        if k in ("sliding", "torsional", "rolling"):
            return float(getattr(self.friction(terrain), k))
        if k in _FLOAT_FIELDS:
            return float(getattr(self, k))
        raise ValueError(f"WarthogParams: unknown parameter {key!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-dict form (TOML layout: scalars, then ``[terrain.<name>]`` tables)."""
        out: dict[str, Any] = {k: float(getattr(self, k)) for k in _FLOAT_FIELDS}
        out["terrain"] = {
            t.name: {"sliding": t.sliding, "torsional": t.torsional, "rolling": t.rolling}
            for t in self.terrains
        }
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "dict") -> WarthogParams:
        """Build from :meth:`to_dict`'s layout; unknown keys raise ValueError naming ``source``."""
        data = dict(data)
        terr = data.pop("terrain", None)
        unknown = sorted(set(data) - set(_FLOAT_FIELDS))
        if unknown:
            raise ValueError(f"{source}: unknown Warthog parameters {unknown}")
        kwargs: dict[str, Any] = {}
        for k, v in data.items():
            if not isinstance(v, int | float) or isinstance(v, bool):
                raise ValueError(f"{source}: parameter {k!r} must be a number, got {v!r}")
            kwargs[k] = float(v)
        if terr is not None:
            if not isinstance(terr, Mapping):
                raise ValueError(f"{source}: [terrain] must be a table of tables")
            terrains = []
            for name, tab in terr.items():
                extra = sorted(set(tab) - {"sliding", "torsional", "rolling"})
                missing = sorted({"sliding", "torsional", "rolling"} - set(tab))
                if extra or missing:
                    raise ValueError(
                        f"{source}: [terrain.{name}] unknown keys {extra}, missing keys {missing}"
                    )
                terrains.append(TerrainFriction(name=name, **{k: float(v) for k, v in tab.items()}))
            kwargs["terrains"] = tuple(terrains)
        return cls(**kwargs)

    def to_toml(self, path: str | Path) -> None:
        """Write the parameters to a TOML file (``path``)."""
        Path(path).write_text(tomli_w.dumps(self.to_dict()))

    @classmethod
    def from_toml(cls, path: str | Path) -> WarthogParams:
        """Read parameters from a TOML file; missing keys take the defaults."""
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{p}: not valid TOML: {err}") from err
        return cls.from_dict(data, source=str(p))


_FLOAT_FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(WarthogParams) if f.name != "terrains"
)


def build_mjcf(params: WarthogParams, terrain: str) -> str:
    """MJCF text of the Warthog on a flat ground of ``terrain``.

    The chassis is a box (inertia only; it does not collide), each wheel a sphere of the wheel
    radius (a point contact with condim 6: sliding, torsional and rolling friction), on a hinge
    about the body's y axis (positive speed drives forward). Front and rear wheels of a side are
    tied by a joint equality, as the robot's side drive does; one motor per side acts on the front
    wheel's joint.
    """
    p = params
    fr = p.friction(terrain)
    m_chassis = p.mass - 4 * p.wheel_mass
    r = p.wheel_radius
    hx, hy = p.wheelbase / 2, p.track / 2
    friction = f"{fr.sliding:.6g} {fr.torsional:.6g} {fr.rolling:.6g}"
    wheels = []
    for name, x, y in (("fl", hx, hy), ("rl", -hx, hy), ("fr", hx, -hy), ("rr", -hx, -hy)):
        wheels.append(
            f"""
      <body name="wheel_{name}" pos="{x:.6g} {y:.6g} {-p.com_height:.6g}">
        <joint name="{name}" type="hinge" axis="0 1 0" armature="{p.wheel_armature:.6g}"
               damping="0.5"/>
        <geom type="sphere" size="{r:.6g}" mass="{p.wheel_mass:.6g}" condim="6"
              friction="{friction}" contype="1" conaffinity="0"/>
      </body>"""
        )
    return f"""<mujoco model="warthog">
  <compiler angle="radian"/>
  <option timestep="{p.physics_dt:.6g}" integrator="implicitfast" cone="elliptic"
          impratio="10" noslip_iterations="0"/>
  <worldbody>
    <geom name="ground" type="plane" size="0 0 1" condim="6" friction="{friction}"
          contype="0" conaffinity="1"/>
    <body name="chassis" pos="0 0 {r + p.com_height:.6g}">
      <freejoint name="root"/>
      <geom type="box" size="{p.chassis_length / 2:.6g} {p.chassis_width / 2:.6g}
            {p.chassis_height / 2:.6g}" mass="{m_chassis:.6g}" contype="0" conaffinity="0"/>
      {"".join(wheels)}
    </body>
  </worldbody>
  <equality>
    <joint joint1="rl" joint2="fl" polycoef="0 1 0 0 0"/>
    <joint joint1="rr" joint2="fr" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <motor name="left" joint="fl" gear="1"/>
    <motor name="right" joint="fr" gear="1"/>
  </actuator>
</mujoco>
"""


class WarthogPlant:
    """MuJoCo Warthog driven at 20 Hz through its low-level wheel-speed servo.

    Args:
        params: the parameter set (default: the calibrated values).
        terrain: one of ``params.terrains`` (asphalt, grass, gravel, sand).
        process_noise: standard deviation of a random body acceleration disturbance, redrawn
            every control step: m/s² along the body's x and y axes and rad/s² about z (0: none).

    Satisfies :class:`nnilqr.vehicles.base.Plant`. The true state ``[p]`` follows
    :attr:`state_names` (``PLANT_STATE_NAMES``).
    """

    spec: VehicleSpec = SPEC
    state_names: tuple[str, ...] = PLANT_STATE_NAMES
    state_units: tuple[str, ...] = PLANT_STATE_UNITS

    def __init__(
        self,
        params: WarthogParams | None = None,
        terrain: str = "asphalt",
        process_noise: float = 0.0,
    ) -> None:
        self.params = WarthogParams() if params is None else params
        self.params.friction(terrain)  # validates the name
        if not (np.isfinite(process_noise) and process_noise >= 0):
            raise ValueError(f"WarthogPlant: process_noise must be >= 0, got {process_noise}")
        self.terrain = terrain
        self.process_noise = float(process_noise)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.params, terrain))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._dof = {n: int(m.jnt_dofadr[m.joint(n).id]) for n in ("fl", "fr", "rl", "rr")}
        self._qpos = {n: int(m.jnt_qposadr[m.joint(n).id]) for n in ("fl", "fr", "rl", "rr")}
        self._chassis = int(m.body("chassis").id)
        self._yaw_inertia = self._total_yaw_inertia()
        self.clipped_commands = 0
        self._rng = np.random.default_rng(0)
        self._built_terrain = terrain
        self._body_mass = self.model.body_mass.copy()
        self._body_inertia = self.model.body_inertia.copy()
        self._mass_scale = 1.0
        self._friction_scale = 1.0
        self.reset()

    @property
    def terrains(self) -> tuple[str, ...]:
        """Names of the terrains this plant can drive on (:meth:`set_terrain`)."""
        return tuple(t.name for t in self.params.terrains)

    def _apply_friction(self) -> None:
        fr = self.params.friction(self.terrain)
        base = np.array([fr.sliding, fr.torsional, fr.rolling])
        self.model.geom_friction[:, :] = base * self._friction_scale

    def set_terrain(self, terrain: str) -> None:
        """Drive onto ``terrain`` (one of :attr:`terrains`) mid-run, the state kept
        (``nnilqr.faults``); a friction scale from :meth:`set_scales` stays."""
        self.params.friction(terrain)  # validates the name
        self.terrain = terrain
        self._apply_friction()

    def set_scales(self, mass: float = 1.0, friction: float = 1.0) -> None:
        """Scale the chassis mass and inertia (a payload) and the contact friction relative to
        the plant as built, mid-run (the state is kept); ``set_scales()`` restores them
        (``nnilqr.faults``).

        Raises:
            ValueError: a scale that is not finite and > 0.
        """
        for name, val in (("mass", mass), ("friction", friction)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(
                    f"WarthogPlant.set_scales: {name} must be finite and > 0, got {val}"
                )
        m, c = self.model, self._chassis
        m.body_mass[:] = self._body_mass
        m.body_inertia[:] = self._body_inertia
        m.body_mass[c] = self._body_mass[c] * mass
        m.body_inertia[c] = self._body_inertia[c] * mass
        self._mass_scale, self._friction_scale = float(mass), float(friction)
        d = self.data
        saved = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.ctrl.copy(), float(d.time))
        mujoco.mj_setConst(m, d)  # derived masses (body_subtreemass); may move the data
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = saved[:4]
        d.time = saved[4]
        self._yaw_inertia = self._total_yaw_inertia()
        self._apply_friction()

    def _total_yaw_inertia(self) -> float:
        mujoco.mj_forward(self.model, self.data)
        return (
            float(self.model.body_subtreemass[self._chassis])
            * 0.25
            * (self.params.chassis_length**2 + self.params.chassis_width**2)
            / 3.0
        )

    # ------------------------------------------------------------------ state
    def _parse_state(self, state: ArrayLike | Mapping[str, float] | None) -> dict[str, float]:
        if state is None:
            return {}
        if isinstance(state, Mapping):
            unknown = sorted(set(state) - set(self.state_names))
            if unknown:
                raise ValueError(
                    f"WarthogPlant.reset: unknown state names {unknown}; known {self.state_names}"
                )
            out = {k: float(v) for k, v in state.items()}
        else:
            arr = np.asarray(state, dtype=np.float64)
            if arr.shape == (len(SPEC.state_names),):
                out = dict(zip(SPEC.state_names, arr.tolist(), strict=True))
            elif arr.shape == (len(self.state_names),):
                out = dict(zip(self.state_names, arr.tolist(), strict=True))
            else:
                raise ValueError(
                    f"WarthogPlant.reset: state must have shape ({len(SPEC.state_names)},) "
                    f"{SPEC.state_names} or ({len(self.state_names)},) {self.state_names}, "
                    f"got {arr.shape}"
                )
        bad = [k for k, v in out.items() if not np.isfinite(v)]
        if bad:
            raise ValueError(f"WarthogPlant.reset: non-finite state entries {bad}")
        return out

    def reset(
        self, seed: int | None = None, state: ArrayLike | Mapping[str, float] | None = None
    ) -> NDArray[np.float64]:
        """Reset the simulation.

        Args:
            seed: seeds the process noise (None: seed 0, so runs stay reproducible).
            state: None (at rest at the origin), a mapping of some of :attr:`state_names`, an
                array ``[2]`` in ``SPEC.state_names`` order (v, w), or ``[p]`` in
                :attr:`state_names` order. Wheel speeds not given follow the kinematic
                relation (v ∓ w·track/2)/r; the speed set points start at (v, w), the servo
                integrators at zero.

        Returns:
            The true state ``[p]``.
        """
        s = self._parse_state(state)
        p = self.params
        self._rng = np.random.default_rng(0 if seed is None else seed)
        self.clipped_commands = 0
        d, m = self.data, self.model
        mujoco.mj_resetData(m, d)
        x, y, th = s.get("x", 0.0), s.get("y", 0.0), s.get("heading", 0.0)
        v, w, vl = s.get("v", 0.0), s.get("w", 0.0), s.get("v_lat", 0.0)
        wl = s.get("wheel_left", (v - w * p.track / 2) / p.wheel_radius)
        wr = s.get("wheel_right", (v + w * p.track / 2) / p.wheel_radius)
        # settle the chassis on its wheels (the sphere bottoms touch z = 0)
        d.qpos[0:3] = (x, y, p.wheel_radius + p.com_height - 0.002)
        d.qpos[3:7] = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
        c, sn = math.cos(th), math.sin(th)
        d.qvel[0:3] = (c * v - sn * vl, sn * v + c * vl, 0.0)
        d.qvel[3:6] = (0.0, 0.0, w)
        for n, val in (("fl", wl), ("rl", wl), ("fr", wr), ("rr", wr)):
            d.qvel[self._dof[n]] = val
        mujoco.mj_forward(m, d)
        # low-level controller state: ramped set points and PI integrators
        self._v_sp, self._w_sp = v, w
        self._int = [0.0, 0.0]
        return self.state()

    def state(self) -> NDArray[np.float64]:
        """The true state ``[p]`` in :attr:`state_names` order."""
        d = self.data
        qw, qx, qy, qz = d.qpos[3:7]
        yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy = float(d.qvel[0]), float(d.qvel[1])
        # free joint: linear velocity in world frame, angular in body frame
        ang = d.qvel[3:6]
        xmat = d.xmat[self._chassis].reshape(3, 3)
        wz = float(xmat[2] @ ang)
        return np.array(
            [
                float(d.qpos[0]),
                float(d.qpos[1]),
                yaw,
                c * vx + s * vy,
                wz,
                -s * vx + c * vy,
                float(d.qvel[self._dof["fl"]]),
                float(d.qvel[self._dof["fr"]]),
            ]
        )

    # ------------------------------------------------------------------ control
    def step(self, u: ArrayLike) -> NDArray[np.float64]:
        """Advance one control period (0.05 s) under command ``u [2]`` = (v_cmd, ω_cmd).

        Non-finite or out-of-bound commands are replaced/clipped by
        :func:`~nnilqr.vehicles.base.sanitize_command` and counted in ``clipped_commands``.

        Returns:
            The true state ``[p]``.
        """
        cmd, changed = sanitize_command(u, SPEC)
        if changed:
            self.clipped_commands += 1
        p, d, m = self.params, self.data, self.model
        h = p.physics_dt
        if self.process_noise > 0:
            a = self._rng.normal(0.0, self.process_noise, size=3)
            mass = float(m.body_subtreemass[self._chassis])
            xm = d.xmat[self._chassis].reshape(3, 3)
            force = xm @ np.array([a[0] * mass, a[1] * mass, 0.0])
            d.xfrc_applied[self._chassis, 0:3] = force
            d.xfrc_applied[self._chassis, 5] = a[2] * self._yaw_inertia
        v_cmd, w_cmd = float(cmd[0]), float(cmd[1])
        dv, dw = p.max_accel * h, p.max_yaw_accel * h
        half_b, r = p.track / 2, p.wheel_radius
        kp, ki, t_max, t_stall = p.kp, p.ki, p.max_torque, p.stall_torque
        w0 = p.no_load_speed
        i_l, i_r = self._dof["fl"], self._dof["fr"]
        qvel, ctrl = d.qvel, d.ctrl
        v_sp, w_sp = self._v_sp, self._w_sp
        integ = self._int
        for _ in range(p.substeps):
            v_sp += min(max(v_cmd - v_sp, -dv), dv)
            w_sp += min(max(w_cmd - w_sp, -dw), dw)
            sp = ((v_sp - w_sp * half_b) / r, (v_sp + w_sp * half_b) / r)
            om = (float(qvel[i_l]), float(qvel[i_r]))
            for k in (0, 1):
                e = sp[k] - om[k]
                # torque the drive can give at this speed: DC-motor line and current limit
                hi = min(t_max, t_stall * (1.0 - om[k] / w0))
                lo = max(-t_max, -t_stall * (1.0 + om[k] / w0))
                raw = kp * e + ki * (integ[k] + e * h)
                tau = min(max(raw, lo), hi)
                if tau == raw:  # conditional integration: no windup while saturated
                    integ[k] += e * h
                ctrl[k] = tau
            mujoco.mj_step(m, d)
        self._v_sp, self._w_sp = v_sp, w_sp
        if self.process_noise > 0:
            d.xfrc_applied[self._chassis, :] = 0.0
        return self.state()


# ====================================================================== calibration


def _check_log(
    commands: ArrayLike, measured: ArrayLike, segment: ArrayLike, dt: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    U = np.asarray(commands, dtype=np.float64)
    Y = np.asarray(measured, dtype=np.float64)
    seg = np.asarray(segment)
    if U.ndim != 2 or U.shape[1] != 2:
        raise ValueError(f"commands must have shape [T, 2] (v_cmd, w_cmd), got {U.shape}")
    if Y.shape != U.shape:
        raise ValueError(f"measured must have shape {U.shape} like commands, got {Y.shape}")
    if seg.shape != (U.shape[0],):
        raise ValueError(f"segment must have shape [{U.shape[0]}], got {seg.shape}")
    bad_u = np.flatnonzero(~np.isfinite(U).all(axis=1))
    bad_y = np.flatnonzero(~np.isfinite(Y).all(axis=1))
    if bad_u.size or bad_y.size:
        raise ValueError(
            f"non-finite rows: commands {bad_u.size} (first {bad_u[:5].tolist()}), "
            f"measured {bad_y.size} (first {bad_y[:5].tolist()})"
        )
    if not (np.isfinite(dt) and abs(dt - SPEC.dt) <= 0.01 * SPEC.dt):
        raise ValueError(f"dt must be the Warthog's control period {SPEC.dt} s, got {dt}")
    return U, Y, seg.astype(np.int64)


def simulate_windows(
    params: WarthogParams,
    commands: NDArray[np.float64],
    measured: NDArray[np.float64],
    windows: Sequence[tuple[int, int]],
    terrain: str,
) -> NDArray[np.float64]:
    """Open-loop replay of each window, re-initialised at the logged (v, w).

    Returns:
        Predicted (v, w) ``[T, 2]`` aligned with ``measured``; NaN outside the compared rows.
    """
    plant = WarthogPlant(params, terrain=terrain)
    pred = np.full_like(measured, np.nan)
    iv, iw = PLANT_STATE_NAMES.index("v"), PLANT_STATE_NAMES.index("w")
    for a, b in windows:
        plant.reset(state={"v": measured[a, 0], "w": measured[a, 1]})
        for k in range(a, b - 1):
            s = plant.step(commands[k])
            pred[k + 1, 0], pred[k + 1, 1] = s[iv], s[iw]
    return pred


def _rmse(pred: NDArray[np.float64], meas: NDArray[np.float64]) -> tuple[float, float]:
    ok = np.isfinite(pred).all(axis=1)
    if not ok.any():
        return float("nan"), float("nan")
    e = pred[ok] - meas[ok]
    return float(np.sqrt(np.mean(e[:, 0] ** 2))), float(np.sqrt(np.mean(e[:, 1] ** 2)))


def replay_rmse(
    params: WarthogParams,
    commands: ArrayLike,
    measured: ArrayLike,
    segment: ArrayLike,
    dt: float = SPEC.dt,
    *,
    terrain: str = "asphalt",
    window_s: float = 10.0,
) -> tuple[float, float]:
    """Replay RMSE of (v m/s, ω rad/s) of the plant over ``window_s`` windows of a log.

    Args:
        params: plant parameters.
        commands: logged commands ``[T, 2]`` (v_cmd, w_cmd), command k applied from row k.
        measured: logged (v, w) ``[T, 2]``.
        segment: contiguous-segment id per row ``[T]`` (windows never cross a boundary).
        dt: row spacing (must be the Warthog's 0.05 s).
        terrain: ground of the plant.
        window_s: window length, s; each window starts at the logged state.

    Returns:
        ``(rmse_v, rmse_w)``.
    """
    U, Y, seg = _check_log(commands, measured, segment, dt)
    wins = replay_windows(seg, dt, window_s, min_s=1.0)
    if not wins:
        raise ValueError(f"log has no segment of at least 1 s ({seg.size} rows)")
    return _rmse(simulate_windows(params, U, Y, wins, terrain), Y)


DEFAULT_FREE: tuple[str, ...] = ("torsional", "max_torque", "max_accel", "max_yaw_accel")

#: lower/upper bounds for the calibration of each free parameter
CALIBRATION_BOUNDS: dict[str, tuple[float, float]] = {
    "sliding": (0.2, 1.5),
    "torsional": (0.0, 0.6),
    "rolling": (0.0, 0.15),
    "max_torque": (50.0, 2000.0),
    "stall_torque": (100.0, 5000.0),
    "no_load_speed": (8.0, 20.0),
    "max_accel": (0.3, 10.0),
    "max_yaw_accel": (0.3, 20.0),
    "kp": (5.0, 2000.0),
    "ki": (0.0, 5000.0),
    "wheelbase": (0.7, 1.4),
    "mass": (150.0, 500.0),
}


def calibrate(
    commands: ArrayLike,
    measured: ArrayLike,
    segment: ArrayLike,
    dt: float = SPEC.dt,
    *,
    terrain: str = "asphalt",
    free: Sequence[str] = DEFAULT_FREE,
    x0: WarthogParams | None = None,
    window_s: float = 10.0,
    max_evaluations: int = 60,
    method: str = "nelder-mead",
    progress: Callable[[int, float], None] | None = None,
) -> tuple[WarthogParams, CalibrationReport]:
    """Fit the plant's free parameters to a log by open-loop replay (scipy.optimize).

    The residual is the (v, ω) replay error over ``window_s`` windows, each re-initialised at the
    logged state, with ω weighted like v (both targets are 0.3 in their units). Parameters are
    scaled to [0, 1] within :data:`CALIBRATION_BOUNDS`. The contact physics has stick-slip, so
    the replay error is a slightly noisy function of the parameters: the default optimizer is a
    bounded Nelder-Mead simplex (15 % initial size); ``method="least_squares"`` uses scipy's
    trust-region least squares with forward differences of 5 % of each range.

    Args:
        commands: ``[T, 2]`` logged (v_cmd, w_cmd).
        measured: ``[T, 2]`` logged (v, w).
        segment: ``[T]`` contiguous-segment ids.
        dt: row spacing, must be 0.05 s.
        terrain: the ground of the log; friction names in ``free`` refer to it.
        free: names of the parameters to fit (keys of :data:`CALIBRATION_BOUNDS`).
        x0: starting parameters (default ``WarthogParams()``).
        window_s: replay window length, s.
        max_evaluations: cap on objective evaluations (each replays all windows).
        method: ``"nelder-mead"`` (default) or ``"least_squares"``.
        progress: called with (evaluation count, current cost) after each evaluation.

    Returns:
        ``(fitted params, CalibrationReport)``.
    """
    from scipy.optimize import least_squares, minimize

    U, Y, seg = _check_log(commands, measured, segment, dt)
    base = WarthogParams() if x0 is None else x0
    base.friction(terrain)
    free = tuple(free)
    if not free:
        raise ValueError("calibrate: free must name at least one parameter")
    for name in free:
        if name.removeprefix("terrain.") not in CALIBRATION_BOUNDS:
            raise ValueError(
                f"calibrate: cannot fit {name!r}; choose from {sorted(CALIBRATION_BOUNDS)}"
            )
    wins = replay_windows(seg, dt, window_s, min_s=1.0)
    if not wins:
        raise ValueError(f"calibrate: log has no segment of at least 1 s ({seg.size} rows)")
    lo = np.array([CALIBRATION_BOUNDS[n.removeprefix("terrain.")][0] for n in free])
    hi = np.array([CALIBRATION_BOUNDS[n.removeprefix("terrain.")][1] for n in free])
    start = np.array([base.value(terrain, n) for n in free])
    z0 = np.clip((start - lo) / (hi - lo), 0.0, 1.0)
    count = [0]

    def params_of(z: NDArray[np.float64]) -> WarthogParams:
        vals = lo + np.clip(z, 0.0, 1.0) * (hi - lo)
        return base.with_values(terrain, dict(zip(free, vals.tolist(), strict=True)))

    compared = np.zeros(seg.size, dtype=bool)
    for a, b in wins:
        compared[a + 1 : b] = True

    def residual(z: NDArray[np.float64]) -> NDArray[np.float64]:
        try:
            pred = simulate_windows(params_of(z), U, Y, wins, terrain)
        except ValueError:  # a parameter combination the model rejects
            return np.full(2 * int(compared.sum()), 1e3)
        ok = compared
        res = np.concatenate([pred[ok, 0] - Y[ok, 0], pred[ok, 1] - Y[ok, 1]])
        res = np.where(np.isfinite(res), res, 1e3)
        count[0] += 1
        if progress is not None:
            progress(count[0], float(np.mean(res**2)))
        return res

    r0 = residual(z0)
    n = r0.size // 2
    rmse0 = (float(np.sqrt(np.mean(r0[:n] ** 2))), float(np.sqrt(np.mean(r0[n:] ** 2))))
    if method == "nelder-mead":
        # a simplex of 15 % of each range around the start, corners kept inside [0, 1]
        simplex = np.tile(z0, (z0.size + 1, 1))
        for i in range(z0.size):
            simplex[i + 1, i] = z0[i] + 0.15 if z0[i] + 0.15 <= 1.0 else z0[i] - 0.15
        sol = minimize(
            lambda z: float(np.mean(residual(z) ** 2)),
            z0,
            method="Nelder-Mead",
            bounds=[(0.0, 1.0)] * z0.size,
            options={
                "initial_simplex": simplex,
                "maxfev": max_evaluations,
                "xatol": 0.005,
                "fatol": 1e-6,
            },
        )
    elif method == "least_squares":
        sol = least_squares(
            residual, z0, bounds=(0.0, 1.0), diff_step=0.05, max_nfev=max_evaluations
        )
    else:
        raise ValueError(
            f"calibrate: method must be 'nelder-mead' or 'least_squares', got {method!r}"
        )
    rf = residual(sol.x)
    fitted = params_of(sol.x)
    report = CalibrationReport(
        free=free,
        initial=tuple(start.tolist()),
        fitted=tuple(fitted.value(terrain, nm) for nm in free),
        channels=RMSE_CHANNELS,
        rmse_initial=rmse0,
        rmse_fitted=(
            float(np.sqrt(np.mean(rf[:n] ** 2))),
            float(np.sqrt(np.mean(rf[n:] ** 2))),
        ),
        windows=len(wins),
        evaluations=count[0],
        message=str(sol.message),
        success=bool(sol.success),
    )
    return fitted, report


# ====================================================================== naive baseline


@dataclass(frozen=True)
class FirstOrderLag:
    """Naive per-channel model y_{k+1} = y_k + (gain·u_k − y_k)·dt/tau (the comparison baseline).

    Attributes:
        gain: steady-state gain per channel ``[2]`` (v, ω).
        tau: time constant per channel ``[2]``, s.
    """

    gain: tuple[float, float]
    tau: tuple[float, float]

    @classmethod
    def fit(
        cls,
        commands: ArrayLike,
        measured: ArrayLike,
        segment: ArrayLike,
        dt: float = SPEC.dt,
    ) -> FirstOrderLag:
        """Least-squares one-step fit of (gain, tau) per channel on consecutive rows."""
        U, Y, seg = _check_log(commands, measured, segment, dt)
        same = seg[1:] == seg[:-1]
        gains, taus = [], []
        for c in (0, 1):
            y0, y1, u0 = Y[:-1, c][same], Y[1:, c][same], U[:-1, c][same]
            # y1 - y0 = a·u0 - b·y0 with a = gain·dt/tau, b = dt/tau
            A = np.stack([u0, -y0], axis=1)
            (a, b), *_ = np.linalg.lstsq(A, y1 - y0, rcond=None)
            b = float(np.clip(b, 1e-3, 1.0))
            gains.append(float(a / b))
            taus.append(dt / b)
        return cls(gain=(gains[0], gains[1]), tau=(taus[0], taus[1]))

    def replay_rmse(
        self,
        commands: ArrayLike,
        measured: ArrayLike,
        segment: ArrayLike,
        dt: float = SPEC.dt,
        *,
        window_s: float = 10.0,
    ) -> tuple[float, float]:
        """Replay RMSE (v, ω) over windows, as :func:`replay_rmse` does for the plant."""
        U, Y, seg = _check_log(commands, measured, segment, dt)
        wins = replay_windows(seg, dt, window_s, min_s=1.0)
        if not wins:
            raise ValueError(f"log has no segment of at least 1 s ({seg.size} rows)")
        g, b = np.asarray(self.gain), dt / np.asarray(self.tau)
        pred = np.full_like(Y, np.nan)
        for a0, b0 in wins:
            y = Y[a0].copy()
            for k in range(a0, b0 - 1):
                y = y + (g * U[k] - y) * b
                pred[k + 1] = y
        return _rmse(pred, Y)


def joystick_command(stick: ArrayLike, state: ArrayLike) -> NDArray[np.float64]:
    """A person's joystick on the Warthog: stick ``[2]`` in [-1, 1] -> (v_cmd, ω_cmd) ``[2]``.

    The sticks scale linearly to the command bounds (±4.5 m/s, ±π rad/s), as the robot's
    teleop node does; ``state`` is not needed (the Warthog's commands are velocities).
    """
    s = np.clip(np.asarray(stick, dtype=np.float64), -1.0, 1.0)
    return s * SPEC.upper_array


RMSE_CHANNELS: tuple[str, ...] = ("v m/s", "w rad/s")
"""The channels a calibration compares, with units."""


@dataclass(frozen=True)
class WarthogNominal:
    """Nominal Warthog model of the learned state ``(v, w)`` (the ``ilqr-nominal`` ablation).

    ``model_step(xm [2], u [2], None) -> xm_next [2]``: one first-order lag per channel, exact
    discretisation at ``dt`` (:func:`nominal_model_step`)::

        v' = v + (1 - exp(-dt / v_tau)) (v_gain v_cmd - v)
        w' = w + (1 - exp(-dt / w_tau)) (w_gain w_cmd - w)

    Nominal means the unicycle kinematics a skid-steer's datasheet promises: the robot does
    what it is told, after a lag (gains 1). The real robot turns far less than commanded
    (w / w_cmd about 0.3-0.5, reproduced by the plant): that is the skid the learned model has
    to discover, and what this ablation leaves out on purpose.

    Attributes:
        v_tau: s, speed lag. Estimate, 0.3 s: the low-level controller's 2 m/s^2 limit
            (WarthogParams.max_accel) takes about that long for the 0.5 m/s steps of tracking.
        w_tau: s, yaw-rate lag. Estimate, 0.2 s (5 rad/s^2 limit, 1 rad/s steps).
        v_gain: steady-state v / v_cmd (nominal 1).
        w_gain: steady-state w / w_cmd (nominal 1: no skid knowledge).
    """

    v_tau: float = 0.3
    w_tau: float = 0.2
    v_gain: float = 1.0
    w_gain: float = 1.0

    def __post_init__(self) -> None:
        for name in ("v_tau", "w_tau", "v_gain", "w_gain"):
            check_field(self, name)


def nominal_model_step(nominal: WarthogNominal | None = None) -> ModelStep:
    """The nominal model as a tracking problem's ``model_step(xm [2], u [2], None) -> [2]``
    (a pure JAX function; see :class:`WarthogNominal`)."""
    import jax.numpy as jnp

    h = WarthogNominal() if nominal is None else nominal
    if not isinstance(h, WarthogNominal):
        raise ValueError(f"warthog nominal model: need a WarthogNominal, got {h!r}")
    kv = 1.0 - math.exp(-SPEC.dt / h.v_tau)
    kw = 1.0 - math.exp(-SPEC.dt / h.w_tau)

    def step(xm: Any, u: Any, model_params: Any) -> Any:
        return jnp.stack(
            [xm[0] + kv * (h.v_gain * u[0] - xm[0]), xm[1] + kw * (h.w_gain * u[1] - xm[1])]
        )

    return step


DEFAULT_WEIGHTS = TrackingWeights(control=(0.001, 0.01))
"""Cost weights: ``B`` = 0.001 (s/m)^2 on v_cmd (holding 4 m/s biases the speed by about
0.2 %), 0.01 (s/rad)^2 on w_cmd."""


def _problem(
    model_step: ModelStep,
    horizon_points: int,
    formulation: str = "frenet",
    weights: TrackingWeights | None = None,
) -> TrackingProblem:
    return unicycle_problem(
        model_step,
        vehicle=SPEC.name,
        control_names=SPEC.control_names,
        bounds=(SPEC.lower, SPEC.upper),
        weights=DEFAULT_WEIGHTS if weights is None else weights,
        dt=SPEC.dt,
        horizon_points=horizon_points,
        formulation=formulation,
    )


def make_plant(file: Path | None = None, terrain: str | None = None) -> tuple[Plant, dict]:
    """The plant with default parameters or those of a TOML ``file`` (from calibrate), on
    ``terrain`` (default asphalt); returns ``(plant, parameters as a dict)``."""
    params = WarthogParams.from_toml(file) if file is not None else WarthogParams()
    plant = WarthogPlant(params, terrain=terrain or TERRAINS[0])
    return plant, params.to_dict()


def _joystick(plant: Plant) -> Any:
    return joystick_command


def calibrate_log(job: CalibrationJob) -> CalibrationResult:
    """The vehicle's calibration (``VehicleDef.calibration``): fit on the job's ``fit`` rows of
    a uniform 20 Hz log with v, w, v_cmd, w_cmd, compare plant, start parameters and a
    first-order lag on its ``held`` rows (v and w RMSE). ``job.terrain`` is the ground the log
    was driven on (its friction can be fitted; default asphalt); ``job.free`` defaults to
    :data:`DEFAULT_FREE`."""
    log, fit, held, segment = job.log, job.fit, job.held, job.segment
    window_s, start = job.window_s, job.start
    terrain = job.terrain or TERRAINS[0]
    U = np.column_stack([log["v_cmd"], log["w_cmd"]])
    Y = np.column_stack([log["v"], log["w"]])
    x0 = WarthogParams.from_toml(start) if start else WarthogParams()
    params, rep = calibrate(
        U[fit], Y[fit], segment[fit], SPEC.dt, terrain=terrain, free=job.free or DEFAULT_FREE,
        x0=x0, window_s=window_s, max_evaluations=job.budget, progress=job.progress,
    )  # fmt: skip
    lag = FirstOrderLag.fit(U[fit], Y[fit], segment[fit], SPEC.dt)
    h = (U[held], Y[held], segment[held], SPEC.dt)
    rows = (
        ("plant, calibrated", replay_rmse(params, *h, terrain=terrain, window_s=window_s)),
        ("plant, start parameters", replay_rmse(x0, *h, terrain=terrain, window_s=window_s)),
        ("first-order lag", lag.replay_rmse(*h, window_s=window_s)),
    )
    return CalibrationResult(
        params, rep, tuple(f"{c.split()[0]} RMSE {c.split()[1]}" for c in RMSE_CHANNELS),
        rows, params.to_toml,
    )  # fmt: skip


DEFINITION = VehicleDef(
    spec=SPEC,
    kinematics="unicycle",
    command_interface="twist",
    description="Clearpath Warthog skid-steer robot (MuJoCo plant), 20 Hz, x = (v, w)",
    problem=_problem,
    nominal_model=nominal_model_step,
    make_plant=make_plant,
    joystick=_joystick,
    log_channels=LOG_CHANNELS,
    default_horizon=DEFAULT_HORIZON,
    default_weights=DEFAULT_WEIGHTS,
    top_speed=4.5,
    terrains=TERRAINS,
    calibration=calibrate_log,
    calibration_channels=("v", "w", "v_cmd", "w_cmd"),
    driver={
        "pursuit_offset": 0.0,
        "lookahead_time": 1.0,
        "lookahead_min": 2.0,
        "lookahead_max": 5.0,
        "speed_kp": 1.0,
        "speed_ki": 0.5,
        "wobble_steer": 0.002,
        "wobble_speed": 0.03,
    },
    real_log="warthog_tamu/warthog_dynamics_data__*.csv",
    # the skid turns far less than commanded: held at full w_cmd for 6 s the calibrated plant
    # turns at 1.1-1.7 rad/s and 1.1-2.6 m/s^2 (v 1-3 m/s); references ask for about 60 % of
    # that, leaving the controller room to correct (measured on the plant; estimates)
    lateral_accel_limit=1.5,
    yaw_rate_limit=1.0,
)
"""The Warthog as the rest of nnilqr sees it."""
