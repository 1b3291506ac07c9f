"""Receding-horizon control: iLQR on a tracking problem, every control period, with fallbacks.

Each step of :class:`MPC`:

1. checks the observation (a non-finite pose or state counts as a failed step; before the
   first finite pose it waits at the safe command instead, up to
   ``MPCConfig.startup_timeout``, then stops with status ``"no_fix_timeout"``);
2. projects the estimated pose on the reference, continuing from the last projection (so a
   figure eight never jumps branches), and cuts the reference window for the horizon: a fixed
   number of points (``MPCConfig.window_points``, so the jitted solver never retraces) spaced
   to cover the horizon's travel at the reference's top speed with a margin;
3. builds the error state and the params pytree, and warm-starts iLQR from the previous plan
   shifted by the periods elapsed since it was made (one in a fixed-rate loop; more when a
   live loop skipped measurements), with a small fixed iteration budget
   (``MPCConfig.iterations``). Error state, params and solve are ONE jit-compiled function
   (:func:`fused_step`, compiled once per problem and settings): a step makes one call into
   XLA and one transfer back, instead of dozens of small eager operations (the plan is
   shifted in numpy afterwards). With ``MPCConfig.backend = "numba"`` the same solve runs as
   one compiled CPU kernel (:mod:`nnilqr.ilqr_numba`, tested equal to the JAX solve);
4. on a usable solve (converged or out of iterations with a finite cost) applies its first
   command; on a failed one applies the previous plan shifted (fallback); after
   ``max_failures`` consecutive failures, or when the vehicle is off the path (cross-track or
   heading error past their limits), or when the pose has stopped changing while the
   measured speed says the vehicle moves (a hung estimator, status ``"stale_pose"``), it
   commands a safe stop that moves the commands toward the vehicle's safe command within its
   rate limits. The stop is latched until :meth:`reset`; with ``MPCConfig.resume`` it is
   released once its cause has been gone ``resume_after`` s, and the restart re-plans cold
   with the commands ramped at the same rate limits (:class:`SafeStopGuard`, shared with the
   baselines).

Given the learned model's ensemble members (``MPC(..., ensemble=...)``), each solved step also
records their predictive spread at (model state, command emitted) (:class:`EnsembleSpread`,
numpy, ``StepRecord.spread``); ``MPCConfig.risk_weight`` lowers the reference speed where it is
large.

Whatever happens inside, every command it returns is finite and within the vehicle's bounds
(a final :func:`~nnilqr.vehicles.base.sanitize_command` guards the guarantee).

The controller interface shared with ``baselines.py`` is :class:`Controller`: ``reset()`` and
``step(obs: Observation) -> (u [m], StepRecord)``.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike, NDArray

from nnilqr import ilqr, ilqr_numba
from nnilqr.adaptation import AdaptationConfig, RLSAdapter, YawGain
from nnilqr.coverage import Coverage
from nnilqr.dynamics import MLPModel, Normalizer
from nnilqr.reference import PathError, Reference, progress_window
from nnilqr.vehicles.base import VehicleSpec, safe_stop_command, sanitize_command
from nnilqr.vehicles.tracking import TrackingProblem

#: solver outcomes whose plan the MPC applies
USABLE = (ilqr.Status.CONVERGED, ilqr.Status.MAX_ITERATIONS)


@dataclass(frozen=True)
class Observation:
    """What the controller knows at one step (from the state estimator).

    Attributes:
        t: time, s.
        pose: estimated ``(x, y, heading)`` ``[3]``, m and rad.
        model_state: the learned model's state ``[n_m]``: Warthog ``(v, w)``, GEM
            ``(v, steer_rate)``.
        steer: GEM road-wheel angle, rad (None for vehicles without one).
        lever: the tracked point's lateral velocity per unit yaw rate, m (the state
            estimator's ``PoseFilter.lever``; 0 when unknown). The tracking problem's
            kinematics use it (vehicles/tracking.py, ``params["lever"]``).
    """

    t: float
    pose: NDArray[np.float64]
    model_state: NDArray[np.float64]
    steer: float | None = None
    lever: float = 0.0

    @property
    def finite(self) -> bool:
        """True when every number in the observation is finite."""
        values = [self.t, self.lever] if self.steer is None else [self.t, self.lever, self.steer]
        values += np.ravel(self.pose).tolist() + np.ravel(self.model_state).tolist()
        return all(map(math.isfinite, values))  # floats: cheaper than ufuncs at this size


#: the OOD warning's margin over ``MPCConfig.ood_threshold``: the threshold is the calibration
#: quantile (0.99) of held-out training data, so 1 % of in-distribution steps exceed it; a
#: warning at the threshold itself fired on the paper's own tracks (scores 1.00-1.06). The
#: per-step score, the policies and the stress suite's OOD share use the threshold itself.
OOD_WARN_MARGIN = 1.5


@dataclass(frozen=True)
class StepRecord:
    """What one controller step did (one row of the run log's solver columns).

    Attributes:
        status: the solver's status name (``"converged"``, ``"max_iterations"``, ...), or
            ``"safe_stop"``, ``"invalid_observation"``, ``"waiting_for_fix"`` and
            ``"no_fix_timeout"`` (:class:`StartupWait`), ``"ood_stop"`` (``MPCConfig.ood_policy``),
            ``"stale_pose"`` (a pose that stopped changing while the vehicle moves,
            :class:`SafeStopGuard`), or the baseline's name. The steps of a latched stop
            report the status of its latest cause.
        iterations: solver iterations run this step (0 when none ran).
        cost: the plan's cost (NaN when none).
        solve_ms: wall time of the step, projection and solve included, ms.
        fallback: the command came from the previous plan shifted, not a fresh solve.
        safe_stop: the command is a safe-stop command.
        s: arc length of the projection, m.
        cross_track: signed cross-track error of the estimated pose, m (left positive).
        heading_error: heading error, rad in (-pi, pi].
        v_ref: reference speed at the projection, m/s.
        ood: out-of-distribution score of the current (model state, last command) against
            the model's training coverage (> 1: outside it; NaN without a coverage).
        spread: the ensemble's predictive spread (:class:`EnsembleSpread`: the RMS over the
            model's outputs of the members' standard deviation of the one-step prediction, in
            member 0's whitened output units) at (current model state, the command emitted);
            NaN without an ensemble of two or more members, and on steps that did not solve.
        yaw_gain: the yaw gain the step planned with (``MPCConfig.yaw_gain``); NaN when off
            and on steps that did not solve.
    """

    status: str
    iterations: int
    cost: float
    solve_ms: float
    fallback: bool
    safe_stop: bool
    s: float
    cross_track: float
    heading_error: float
    v_ref: float
    ood: float = math.nan
    spread: float = math.nan
    yaw_gain: float = math.nan


class StartupWait:
    """The wait for the first fix, shared by the MPC and the baselines.

    Until an observation with a finite pose arrives, an observation whose pose is non-finite
    but whose other numbers are finite is a wait, not a failure. Past ``timeout`` seconds of
    waiting (observation time) the wait has timed out, latched until :meth:`reset`.

    Args:
        timeout: s, the longest wait (finite, > 0).
    """

    def __init__(self, timeout: float) -> None:
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"StartupWait: timeout must be positive and finite, got {timeout!r}")
        self.timeout = float(timeout)
        self.reset()

    def reset(self) -> None:
        """Wait again from the next observation."""
        self.initialised = False  # an observation with a finite pose has arrived
        self.timed_out = False
        self._t0: float | None = None  # time of the first observation waited on

    def check(self, obs: Observation) -> str | None:
        """``"waiting_for_fix"`` or ``"no_fix_timeout"`` while ``obs`` comes before the first
        pose; None once the controller should handle observations itself."""
        if self.timed_out:
            return "no_fix_timeout"
        if self.initialised:
            return None
        rest = [np.asarray(obs.model_state, float), np.asarray([obs.lever, obs.t], float)]
        if obs.steer is not None:
            rest.append(np.asarray([obs.steer], float))
        if not all(np.all(np.isfinite(r)) for r in rest):
            return None  # something besides the pose is missing: the controller's failure
        if np.all(np.isfinite(np.asarray(obs.pose, float))):
            self.initialised = True
            return None
        if self._t0 is None:
            self._t0 = float(obs.t)
        if obs.t - self._t0 > self.timeout:
            self.timed_out = True
            return "no_fix_timeout"
        return "waiting_for_fix"


class SafeStopGuard:
    """The latched safe stop shared by the MPC and the baselines: its cause, the stale-pose
    rule, and the policy for leaving it.

    Time is counted in control periods (``spec.dt`` per :meth:`observe` or :meth:`may_resume`
    call), not from the observations' clock, so a frozen or jumping clock cannot hide a
    frozen pose or shorten the wait before a resume.

    Stale pose: the pose ``[3]`` has not changed (bit for bit: a hung estimator repeats its
    last output) for more than ``stale_pose_after`` s of periods in which the measured speed
    exceeded ``stale_pose_speed``. A live estimator moves the pose every period while the
    vehicle moves (odometry prediction); raw fixes held between receiver updates repeat for
    one fix period, so ``stale_pose_after`` must exceed the longest fix period in use.

    Resume (``resume=True``): while stopped, each period in which the cause is gone counts
    toward ``resume_after``; a period in which it is not resets the count. The cause is gone
    when the observation is valid (the caller passes ``ok``), the projection lies within
    ``resume_margin`` times the cross-track and heading limits, and the pose has changed
    within the last ``stale_pose_after`` s; as ``resume_after`` exceeds ``stale_pose_after``
    (the configurations check it), a pose frozen at standstill never resumes. After
    a resume the commands ramp from the stopped command at the vehicle's stop rates
    (``spec.stop_rates``) until they reach the controller's (:meth:`limit`).

    Args:
        spec: the vehicle (``dt``, ``stop_rates``).
        max_cross_track: m, the controller's cross-track limit.
        max_heading_error: rad, its heading limit.
        resume: leave a safe stop once its cause has been gone ``resume_after`` s.
        resume_after: s.
        resume_margin: fraction in (0, 1] of the limits the vehicle must be within to resume.
        stale_pose_after: s.
        stale_pose_speed: m/s.
    """

    def __init__(
        self,
        spec: VehicleSpec,
        *,
        max_cross_track: float,
        max_heading_error: float,
        resume: bool,
        resume_after: float,
        resume_margin: float,
        stale_pose_after: float,
        stale_pose_speed: float,
    ) -> None:
        self.spec = spec
        self.dt = float(spec.dt)
        self.max_cross_track = float(max_cross_track)
        self.max_heading_error = float(max_heading_error)
        self.resume = bool(resume)
        self.resume_after = float(resume_after)
        self.resume_margin = float(resume_margin)
        self.stale_pose_after = float(stale_pose_after)
        self.stale_pose_speed = float(stale_pose_speed)
        self.reset()

    #: the configuration fields the guard reads (``MPCConfig`` and ``baselines.SafetyConfig``)
    FIELDS: ClassVar[tuple[str, ...]] = (
        "max_cross_track",
        "max_heading_error",
        "resume",
        "resume_after",
        "resume_margin",
        "stale_pose_after",
        "stale_pose_speed",
    )

    @classmethod
    def from_config(cls, spec: VehicleSpec, config: Any) -> SafeStopGuard:
        """The guard of a controller's ``config`` (any object with :attr:`FIELDS`)."""
        return cls(spec, **{name: getattr(config, name) for name in cls.FIELDS})

    def reset(self) -> None:
        """Not stopped; forget the pose history and the resume count."""
        self.stopping = False
        self.cause = ""  # the status of the stop's latest cause ("safe_stop", "stale_pose", ...)
        self.resumes = 0  # resumes since the last reset
        self.ramping = False  # commands are ramping up after a resume
        self._clear_s = 0.0  # s the cause has been gone, while stopped
        self._pose: NDArray[np.float64] | None = None
        self._moving_unchanged_s = 0.0  # s moving with an unchanged pose
        self._since_change_s = 0.0  # s since the pose last changed

    def latch(self, cause: str = "safe_stop") -> None:
        """Stop (or stay stopped) because of ``cause`` now: the resume count starts over."""
        self.stopping = True
        self.cause = cause
        self._clear_s = 0.0
        self.ramping = False

    def interrupt(self) -> None:
        """While stopped, a period whose observation is unusable: the resume count starts over."""
        self._clear_s = 0.0

    def observe(self, pose: ArrayLike, speed: float) -> bool:
        """Record one period's finite pose ``[3]`` and measured speed (m/s); True when the pose
        is stale (class docstring)."""
        p = np.array(pose, dtype=np.float64)
        if self._pose is not None and np.array_equal(p, self._pose):
            self._since_change_s += self.dt
            if abs(speed) > self.stale_pose_speed:
                self._moving_unchanged_s += self.dt
        else:
            self._moving_unchanged_s = self._since_change_s = 0.0
        self._pose = p
        return self._moving_unchanged_s > self.stale_pose_after + 1e-9

    def off_path(self, proj: Any, margin: float = 1.0) -> bool:
        """True when ``proj`` (a ``Projection``) lies beyond ``margin`` times the limits."""
        return bool(
            not (abs(proj.cross_track) <= margin * self.max_cross_track)
            or not (abs(proj.heading_error) <= margin * self.max_heading_error)
        )

    def may_resume(self, proj: Any, ok: bool = True) -> bool:
        """While stopped, one period with projection ``proj``: True, and the stop released,
        once the cause has been gone ``resume_after`` s (never without ``resume``); ``ok``:
        the caller's own conditions hold (a valid observation, no other cause)."""
        fresh = self._since_change_s <= self.stale_pose_after + 1e-9
        clear = ok and fresh and not self.off_path(proj, self.resume_margin)
        self._clear_s = self._clear_s + self.dt if clear else 0.0
        if not self.resume or self._clear_s < self.resume_after - 1e-9:
            return False
        self.stopping, self.cause, self._clear_s = False, "", 0.0
        self.resumes += 1
        self.ramping = self.spec.stop_rates is not None
        return True

    def limit(self, u: ArrayLike, u_last: ArrayLike) -> NDArray[np.float64]:
        """The command ``[m]`` to send for the controller's ``u [m]``: after a resume, at most
        ``stop_rates * dt`` from ``u_last [m]`` until the two agree; else ``u`` itself."""
        u = np.asarray(u, dtype=np.float64)
        if not self.ramping or self.spec.stop_rates is None:
            return u
        last = np.asarray(u_last, dtype=np.float64)
        step = np.asarray(self.spec.stop_rates, dtype=np.float64) * self.dt
        delta = np.where(np.isfinite(u - last), u - last, 0.0)
        if np.all(np.abs(delta) <= step):
            self.ramping = False
        return last + np.clip(delta, -step, step)


class Controller(Protocol):
    """A path-tracking controller: the interface of :class:`MPC` and of ``baselines.py``."""

    spec: VehicleSpec
    name: str

    def reset(self, s0: float | None = None) -> None:
        """Forget the previous run (plans, projections, latched safe stop). ``s0``: the arc
        length the vehicle starts at (first projection searched near it; None: global)."""
        ...

    def step(self, obs: Observation) -> tuple[NDArray[np.float64], StepRecord]:
        """One control period: command ``[m]`` (finite, within bounds) and its record."""
        ...


#: the longest horizon an MPCConfig takes, steps (50 s at 20 Hz; the tuned files use 35-76)
MAX_HORIZON = 1000


@dataclass(frozen=True)
class MPCConfig:
    """Receding-horizon settings, with their defaults and why.

    Attributes:
        horizon: N steps (about 2 s: 60 for the GEM at 30 Hz, 40 for the Warthog at 20 Hz).
        iterations: iLQR iterations per step from the warm start (a small fixed budget keeps
            the step time bounded; 3 measured enough when warm-started).
        bounds: iLQR bound handling, ``"box"`` (default) or ``"clamp"`` (the paper's).
        backend: ``"numba"`` (default: the compiled CPU kernel of :mod:`nnilqr.ilqr_numba`,
            tested equal to the JAX solve; measured about 2x less CPU per warm closed-loop
            step, ``benchmarks/bench_mpc.py``) or ``"jax"`` (:func:`fused_step`, one jitted
            call per solve: the reference, and the path for user-defined problems). A problem
            the kernel does not know (a kinematics family or model it has not compiled) is
            solved with JAX; ``MPC.backend`` says which one runs, ``MPC.backend_note`` why.
        cold_start_solves: at the first step there is no previous plan; the solver runs this
            many warm-started budgets in a row (same compiled function) to converge first.
        max_failures: consecutive failed steps (solver failure or invalid observation) that
            trigger a safe stop; before that the previous plan shifted is applied.
        max_cross_track: |cross-track error| in m beyond which the vehicle is off the path
            and is stopped.
        max_heading_error: |heading error| in rad beyond which the vehicle is stopped.
        window_points: rows of the reference window (fixed: part of the compiled shape).
        window_margin: the window covers ``margin * horizon * dt * top speed`` of path.
        min_window_ds: smallest spacing of the window rows, m.
        projection_window: search half-width in m of arc length around the last projection.
        startup_timeout: s. Until the first observation with a finite pose (a GNSS receiver
            takes seconds to its first fix, and a latency delays it), the controller waits:
            it commands the vehicle's safe command, status ``"waiting_for_fix"``, and these
            steps are not failures. Past this time without a pose it stops with status
            ``"no_fix_timeout"`` (latched until :meth:`MPC.reset`). Default 5 s.
        ood_policy: what a step does when the OOD score (``StepRecord.ood``, from the MPC's
            ``coverage``) exceeds ``ood_threshold``: ``"warn"`` (default) records it (and warns
            once per run, at :data:`OOD_WARN_MARGIN` times the threshold), ``"slow"`` also
            scales the reference speed by ``ood_slow_factor``, ``"stop"`` makes a safe stop
            (status ``"ood_stop"``, latched like the others).
        ood_threshold: the score above which a step is out of distribution (1: beyond the
            calibration quantile of held-out training data).
        ood_slow_factor: reference-speed scale of the ``"slow"`` policy, in (0, 1].
        resume: leave a safe stop once its cause has been gone ``resume_after`` s
            (:class:`SafeStopGuard`: observations valid, the path within ``resume_margin`` of
            the limits, the pose updating, no OOD stop); the restart re-plans cold and ramps
            the commands at the vehicle's stop rates. Default False: on a real vehicle a stop
            stays latched until :meth:`MPC.reset` (an operator decides); the fault campaign's
            "resume" rows turn it on.
        resume_after: s the cause must be gone before a resume (default 2 s: longer than a
            GNSS outage the estimator rides through, short enough to go on after one).
        resume_margin: fraction in (0, 1] of ``max_cross_track`` and ``max_heading_error``
            the vehicle must be within to resume (default 0.5: not at the limit's edge).
        stale_pose_after: s. A pose that stays bit-for-bit unchanged for longer than this
            while the measured speed exceeds ``stale_pose_speed`` is stale (a hung
            estimator): safe stop, status ``"stale_pose"``. Default 0.5 s: a stop within 1 s
            of the freeze, and above the 0.2 s between fixes of a 5 Hz receiver whose raw
            pose is used without an estimator.
        stale_pose_speed: m/s, the measured speed above which the pose must change (0.3).
        adaptation: fit the learned model's last layer online (:mod:`nnilqr.adaptation`,
            recursive least squares) on each step's (previous model state, command) ->
            current model state, and plan on the adapted model. Default False (the trained
            model, as in the paper). Needs an MLP model.
        adaptation_forgetting: the RLS forgetting factor in (0, 1] (memory ``1 / (1 - f)``
            steps; default 0.995, 10 s at 20 Hz).
        adaptation_parameters: what adapts: ``"bias"`` (default, the output offset),
            ``"last_layer"`` or ``"all"`` (:class:`~nnilqr.adaptation.AdaptationConfig`).
        adaptation_prior_variance: the prior covariance around the trained parameters and
            the bound of the covariance, whitened units (default 0.01).
        adaptation_max_deviation: the largest change of any adapted parameter from the trained
            one, whitened units; beyond it the adapter falls back to the trained model.
        adaptation_outputs: the learned model's states whose outputs adapt (names, e.g.
            ``["v"]``: a speed offset only), or None (default): all of them.
        yaw_gain: scale the kinematic bicycle's yaw rate ``v tan(phi) / L`` by the measured
            over the kinematic yaw rate, fitted online on the observations so far
            (:class:`~nnilqr.adaptation.YawGain`: past data only, from the periods the
            vehicle steers, back to 1 on long straights, clipped to [0.7, 1.3]), so that a car
            that understeers in fast bends is planned as one.
            Default False (the geometry, as in the paper). Bicycle problems only (other
            families learn their yaw rate). ``StepRecord.yaw_gain`` records it.
        yaw_gain_memory: s (> 0), the fit's forgetting time constant (default 2 s).
        launch_speed: m/s. A reference recorded or planned from rest has a speed near zero at
            its start, and the error state tracks the reference speed at the vehicle's own
            progress: at rest the target stays near zero, the speed error too small for the
            solver to push through the drive's dead band, and the vehicle never leaves rest.
            While the vehicle is slower than this and the reference speed rises ahead (the
            window's rows up to its fastest), the reference speed is floored at
            ``min(launch_speed, fastest)`` (:func:`launch_floor`); a reference that slows
            ahead (a stop at the end) is never raised. Default 1.0 m/s (0.5 did not get the
            GEM through its pedal dead band with RTK-class sensing); 0 turns it off.
        risk_weight: >= 0, default 0 (off). With an ensemble (``MPC(..., ensemble=...)``, two
            or more members) each solved step scales the reference speed of the projected
            point and of the whole window by ``1 / (1 + risk_weight * spread)``, ``spread``
            the :class:`EnsembleSpread` at (current model state, the warm start's command for
            now: the previous plan's, or the last command before the first solve), before the
            launch floor; so the MPC plans slower where the members disagree. The solver and
            its compiled kernel are unchanged (only the reference it tracks); the recorded
            ``v_ref`` stays the path's. Without an ensemble it does nothing.
        mu_carry_max: >= 0, the largest regularization ``mu`` a solve hands to the next
            step's warm start (each step starts from the last solve's ``mu``, at most this).
            Line searches that keep failing raise ``mu`` (Levenberg-Marquardt), and a huge
            ``mu`` freezes the plan: every step then moves its warm start by almost nothing
            and reports convergence while the tracking error grows (measured: the GEM with
            RTK-class sensing, one seed in five, ``mu`` 5e8, off the path by 4 m and stopped).
            Default 1e3 (0, 1 and 1e3 all kept that run on the path, 2.7 cm ACE); 0 starts
            every step unregularized.
        command_lower: per command, in the vehicle's command order and units, a lower bound
            tighter than the vehicle's own (``VehicleSpec.lower``), or None (the vehicle's).
        command_upper: the same for the upper bounds: e.g. a speed limit for a first drive of
            a robot, or a throttle the ground can carry (on ice the GEM's drive wheels spin
            above about half throttle; ``README``, Stress). The MPC plans and emits within the
            tighter of both; the limits must lie within the vehicle's bounds and hold its
            safe command (a safe stop stays possible: :func:`command_limits`).
    """

    horizon: int = 60
    iterations: int = 3
    bounds: str = "box"
    backend: str = "numba"
    cold_start_solves: int = 10
    max_failures: int = 5
    max_cross_track: float = 4.0
    max_heading_error: float = math.radians(80.0)
    window_points: int = 128
    window_margin: float = 1.5
    min_window_ds: float = 0.05
    projection_window: float = 10.0
    startup_timeout: float = 5.0
    ood_policy: str = "warn"
    ood_threshold: float = 1.0
    ood_slow_factor: float = 0.5
    resume: bool = False
    resume_after: float = 2.0
    resume_margin: float = 0.5
    stale_pose_after: float = 0.5
    stale_pose_speed: float = 0.3
    adaptation: bool = False
    adaptation_forgetting: float = 0.995
    adaptation_parameters: str = "bias"
    adaptation_prior_variance: float = 0.01
    adaptation_max_deviation: float = 5.0
    adaptation_outputs: tuple[str, ...] | None = None
    yaw_gain: bool = False
    yaw_gain_memory: float = 2.0
    launch_speed: float = 1.0
    risk_weight: float = 0.0
    mu_carry_max: float = 1e3
    command_lower: tuple[float, ...] | None = None
    command_upper: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.adaptation_outputs is not None:
            names = self.adaptation_outputs
            if isinstance(names, str) or not names or not all(isinstance(n, str) for n in names):
                raise ValueError(
                    f"MPCConfig.adaptation_outputs must be a list of the model's state names "
                    f"(or unset: all), got {names!r}"
                )
            object.__setattr__(self, "adaptation_outputs", tuple(names))
        for name in ("command_lower", "command_upper"):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                vals = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(
                    f"MPCConfig.{name} must be a list of numbers (one per command), got {v!r}"
                ) from None
            if not vals or not all(map(math.isfinite, vals)):
                raise ValueError(f"MPCConfig.{name} must be finite numbers, one per command, "
                                 f"got {v!r}")  # fmt: skip
            object.__setattr__(self, name, vals)
        lo, hi = self.command_lower, self.command_upper
        if lo is not None and hi is not None:
            if len(lo) != len(hi):
                raise ValueError(
                    f"MPCConfig.command_lower and command_upper must have one entry per "
                    f"command each, got {len(lo)} and {len(hi)}"
                )
            if any(a > b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(
                    f"MPCConfig.command_lower {list(lo)} must not exceed command_upper {list(hi)}"
                )
        if not (self.mu_carry_max >= 0.0 and math.isfinite(self.mu_carry_max)):
            raise ValueError(
                f"MPCConfig.mu_carry_max must be >= 0 and finite, got {self.mu_carry_max!r}"
            )
        if not (math.isfinite(self.risk_weight) and self.risk_weight >= 0.0):
            raise ValueError(
                f"MPCConfig.risk_weight must be >= 0 and finite, got {self.risk_weight!r}"
            )
        if not (math.isfinite(self.launch_speed) and self.launch_speed >= 0.0):
            raise ValueError(
                f"MPCConfig.launch_speed must be >= 0 m/s and finite, got {self.launch_speed!r}"
            )
        if not isinstance(self.adaptation, bool):
            raise ValueError(f"MPCConfig.adaptation must be True or False, got {self.adaptation!r}")
        if not isinstance(self.yaw_gain, bool):
            raise ValueError(f"MPCConfig.yaw_gain must be True or False, got {self.yaw_gain!r}")
        try:
            _ = self.adaptation_config
        except ValueError as exc:  # "AdaptationConfig.X ..." names MPCConfig.adaptation_X
            name, rest = str(exc).split(" ", 1)
            raise ValueError(
                f"MPCConfig.adaptation_{name.removeprefix('AdaptationConfig.')} {rest}"
            ) from None
        for name in ("horizon", "iterations", "cold_start_solves", "max_failures", "window_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"MPCConfig.{name} must be an integer >= 1, got {v!r}")
        if self.horizon > MAX_HORIZON:
            raise ValueError(
                f"MPCConfig.horizon must be at most {MAX_HORIZON} steps, got {self.horizon} (a "
                f"solve's work grows with it: minutes per step at this length)"
            )
        if self.window_points < 2:
            raise ValueError(f"MPCConfig.window_points must be >= 2, got {self.window_points}")
        if self.bounds not in ("box", "clamp"):
            raise ValueError(f"MPCConfig.bounds must be 'box' or 'clamp', got {self.bounds!r}")
        if self.backend not in ("jax", "numba"):
            raise ValueError(f"MPCConfig.backend must be 'jax' or 'numba', got {self.backend!r}")
        if self.ood_policy not in ("warn", "slow", "stop"):
            raise ValueError(
                f"MPCConfig.ood_policy must be 'warn', 'slow' or 'stop', got {self.ood_policy!r}"
            )
        if not 0.0 < self.ood_slow_factor <= 1.0:
            raise ValueError(
                f"MPCConfig.ood_slow_factor must lie in (0, 1], got {self.ood_slow_factor}"
            )
        if not isinstance(self.resume, bool):
            raise ValueError(f"MPCConfig.resume must be True or False, got {self.resume!r}")
        if not self.resume_after > self.stale_pose_after:  # a frozen pose never clears
            raise ValueError(
                f"MPCConfig.resume_after ({self.resume_after}) must exceed stale_pose_after "
                f"({self.stale_pose_after}): a pose frozen at standstill must never resume"
            )
        if not 0.0 < self.resume_margin <= 1.0:
            raise ValueError(
                f"MPCConfig.resume_margin must lie in (0, 1], got {self.resume_margin}"
            )
        for name in (
            "max_cross_track",
            "max_heading_error",
            "window_margin",
            "min_window_ds",
            "projection_window",
            "startup_timeout",
            "ood_threshold",
            "resume_after",
            "stale_pose_after",
            "stale_pose_speed",
            "yaw_gain_memory",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"MPCConfig.{name} must be positive and finite, got {v!r}")

    @property
    def adaptation_config(self) -> AdaptationConfig:
        """The online adaptation's settings (used when ``adaptation`` is True)."""
        return AdaptationConfig(
            forgetting=self.adaptation_forgetting,
            parameters=self.adaptation_parameters,
            prior_variance=self.adaptation_prior_variance,
            max_deviation=self.adaptation_max_deviation,
        )

    @property
    def settings(self) -> ilqr.Settings:
        """The iLQR settings of one MPC step."""
        return ilqr.Settings(bounds=self.bounds, max_iterations=self.iterations)


class StepOutput(NamedTuple):
    """What :func:`fused_step` returns (device arrays; shapes with ``N`` steps, ``m`` commands)."""

    U: jax.Array  # [N, m] the solved plan (finite, within bounds, whatever the status)
    cost: jax.Array  # [] its cost
    iterations: jax.Array  # [] iterations run
    mu: jax.Array  # [] final regularization (the next warm start's mu0)
    status: jax.Array  # [] int, an ilqr.Status


def solve_inputs(
    problem: TrackingProblem,
    pose: jax.Array,
    model_state: jax.Array,
    point: jax.Array,
    steer: jax.Array,
    accel: jax.Array,
    u_prev: jax.Array,
    lever: jax.Array,
    window: jax.Array,
    model_params: Any,
    yaw_gain: Any = 1.0,
) -> tuple[jax.Array, dict[str, Any]]:
    """The solver's ``(x0 [n], params)`` of one MPC step (traceable; :func:`fused_step`'s first
    half, arguments as there)."""
    proj = dict(zip(("s", "x", "y", "heading", "curvature", "speed"), point, strict=True))
    x0 = problem.error_state(
        pose,
        model_state,
        proj,
        steer=steer if "phi" in problem.state_names else None,
        accel=accel,
        u_prev=u_prev if problem.weights.smooth else None,
        lever=lever,
        yaw_gain=yaw_gain,
    )
    return x0, problem.make_params(
        window, model_params, check=False, lever=lever, yaw_gain=yaw_gain
    )


def _fused_step(
    problem: TrackingProblem,
    settings: ilqr.Settings,
    pose: jax.Array,
    model_state: jax.Array,
    point: jax.Array,
    steer: jax.Array,
    accel: jax.Array,
    u_prev: jax.Array,
    lever: jax.Array,
    window: jax.Array,
    model_params: Any,
    U0: jax.Array,
    mu0: jax.Array,
    lower: jax.Array,
    upper: jax.Array,
    yaw_gain: Any = 1.0,
) -> StepOutput:
    x0, params = solve_inputs(
        problem, pose, model_state, point, steer, accel, u_prev, lever, window, model_params,
        yaw_gain,
    )  # fmt: skip
    sol = ilqr.solve_pure(
        problem.dynamics,
        problem.cost,
        problem.terminal_cost,
        settings,
        x0,
        U0,
        params,
        lower,
        upper,
        mu0,
    )
    return StepOutput(sol.U, sol.cost, sol.iterations, sol.mu, sol.status)


fused_step = jax.jit(_fused_step, static_argnums=(0, 1))
"""One MPC solve as a single compiled call (problem and settings static; the problem is hashed
by identity, so one compilation per problem object and settings).

Args: ``(problem, settings, pose [3], model_state [n_m], point [6] = (s, x, y, heading,
curvature, speed) of the projection, steer [] (ignored without a steering state), accel [],
u_prev [m] (ignored without a control-rate penalty), lever [], window [K, 6], model_params,
U0 [N, m], mu0 [], lower [N, m], upper [N, m], yaw_gain [] = 1 (the kinematic bicycle's yaw
rate scaled by it: ``TrackingProblem.make_params``))``. Returns a :class:`StepOutput`.
"""


class EnsembleSpread:
    """The predictive spread of an ensemble of learned models at one (state, command) point,
    in numpy: a few small matrix products for all members at once, no JAX dispatch.

    Definition: with ``f_k`` the ``K`` members and ``s = out_std`` of member 0 (the standard
    deviation of its training target per output: the model's whitened output unit),

        ``sd_i = std_k f_k(x, u)_i``  (population standard deviation, ``ddof = 0``), and
        ``spread(x, u) = sqrt(mean_i (sd_i / s_i)^2)``,

    the RMS over the ``n`` outputs of the members' disagreement on the one-step prediction in
    whitened output units: 0 when the members agree, about 1 when they disagree as much as the
    training targets vary (for a model predicting increments, as much as a typical one-period
    change). :meth:`per_channel` gives ``sd [n]`` in the state's units.

    The members' forward pass (:meth:`predict`, tested equal to ``MLPModel.predict``) has each
    member's input whitening folded into its first layer, and its output de-normalization,
    linear skip and increment mask into its last layer and one affine map of ``(x, u)``; the
    first layer and the affine map of all members are one matrix each.

    Args:
        members: ``K >= 2`` models with the same state and command names, activation and
            layer shapes (as ``dynamics.load_ensemble`` returns them; member 0 is the model
            the MPC plans on).

    Raises:
        ValueError: fewer than two members, or members that differ in names, activation or
            layer shapes.
    """

    def __init__(self, members: Sequence[MLPModel]) -> None:
        members = tuple(members)
        if len(members) < 2:
            raise ValueError(f"EnsembleSpread: needs at least 2 members, got {len(members)}")
        m0 = members[0]
        shapes = [np.shape(a) for layer in m0.weights for a in layer]
        for k, mem in enumerate(members[1:], start=1):
            same = (mem.state_names, mem.control_names, mem.activation) == (
                m0.state_names,
                m0.control_names,
                m0.activation,
            )
            if not same or [np.shape(a) for layer in mem.weights for a in layer] != shapes:
                raise ValueError(
                    f"EnsembleSpread: member {k} differs from member 0 in names, activation or "
                    "layer shapes"
                )
        K, n = len(members), m0.n
        self.members = K
        self.n, self.m = n, m0.m
        self.state_names = m0.state_names
        self.state_units = m0.state_units
        self._act = _NUMPY_ACTIVATIONS[m0.activation]

        def stack(get: Any) -> NDArray[np.float64]:
            return np.stack([np.asarray(get(mem), dtype=np.float64) for mem in members])

        Ws = [stack(lambda mem, i=i: mem.weights[i][0]) for i in range(len(m0.weights))]
        bs = [stack(lambda mem, i=i: mem.weights[i][1]) for i in range(len(m0.weights))]
        nm = {
            f.name: stack(lambda mem, f=f.name: getattr(mem.normalizer, f))
            for f in fields(Normalizer)
        }
        shift = nm["in_mean"] / nm["in_std"]  # [K, n+m]: z = xu / in_std - shift
        o_std = nm["out_std"][:, None, :]  # [K, 1, n]
        lin, b_out = nm["linear"], bs[-1]
        if len(Ws) == 1:  # no hidden layer: the output layer reads z like the skip
            lin = lin + Ws[0]
        # the affine part of every member, y_aff = xu @ A + c: [n+m, K n] and [K n]
        A = (lin / nm["in_std"][:, :, None]) * o_std
        A[:, np.arange(n), np.arange(n)] += nm["delta_mask"]
        c = (b_out - np.einsum("kd,kdn->kn", shift, lin)) * nm["out_std"] + nm["out_mean"]
        self._A = np.ascontiguousarray(A.transpose(1, 0, 2).reshape(-1, K * n))
        self._c = c.reshape(K * n)
        self._W0 = self._b0 = None
        self._hidden: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
        if len(Ws) > 1:
            h0 = Ws[0].shape[2]
            W0 = Ws[0] / nm["in_std"][:, :, None]  # [K, n+m, h0]
            b0 = bs[0] - np.einsum("kd,kdh->kh", shift, Ws[0])
            self._W0 = np.ascontiguousarray(W0.transpose(1, 0, 2).reshape(-1, K * h0))
            self._b0 = b0.reshape(K * h0)
            self._h0 = h0
            self._hidden = [(W, b[:, None, :]) for W, b in zip(Ws[1:-1], bs[1:-1], strict=True)]
            self._W_out = Ws[-1] * o_std  # [K, h, n]
        self._scale = 1.0 / nm["out_std"][0]  # member 0's whitened output unit

    def predict(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Every member's next state ``[K, n]`` at state ``x [n]`` and command ``u [m]``."""
        xu = np.concatenate([np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)])
        y = (xu @ self._A + self._c).reshape(self.members, self.n)
        if self._W0 is not None:
            h = self._act(xu @ self._W0 + self._b0).reshape(self.members, 1, self._h0)
            for W, b in self._hidden:
                h = self._act(h @ W + b)
            y = y + (h @ self._W_out)[:, 0, :]
        return y

    def per_channel(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """``sd [n]``: the members' standard deviation (``ddof = 0``) of each next-state output
        at ``x [n]``, ``u [m]``, in the state's units (``state_units``); 0, to rounding,
        where the members agree (computed on the differences from member 0's prediction, a
        shift the deviation does not see, so no large mean cancels)."""
        d = self.predict(x, u)
        d = d - d[0]
        d = d - np.add.reduce(d, axis=0) / self.members
        return np.sqrt(np.add.reduce(d * d, axis=0) / self.members)

    def __call__(self, x: ArrayLike, u: ArrayLike) -> float:
        """The spread (class docstring) at ``x [n]``, ``u [m]``: a float >= 0 (NaN when the
        point or a prediction is not finite)."""
        w = self.per_channel(x, u) * self._scale
        return float(np.sqrt(np.add.reduce(w * w) / self.n))


#: the hidden activations of ``dynamics.ACTIVATIONS``, in numpy (:class:`EnsembleSpread`)
_NUMPY_ACTIVATIONS: dict[str, Any] = {
    "relu": lambda a: np.maximum(a, 0.0),
    "tanh": np.tanh,
    "softplus": lambda a: np.logaddexp(0.0, a),
}


class MPC:
    """iLQR model-predictive path tracking (module docstring).

    Args:
        problem: the vehicle's tracking problem, built with
            ``horizon_points = config.window_points``.
        model_params: the learned model's parameters (passed through ``params``).
        reference: the path to track.
        spec: the vehicle (bounds, dt, safe command and its rate limits).
        config: receding-horizon settings.
        name: the controller's name in reports.
        coverage: the model's training coverage: the OOD score of each step (None: none).
        ensemble: the learned model's ensemble members (``dynamics.load_ensemble``; member 0
            is the model the solver plans on, ``model_params``): each solved step records
            their predictive spread (``StepRecord.spread``, :class:`EnsembleSpread`) and
            ``MPCConfig.risk_weight`` may act on it. None or a single member: no spread (NaN),
            the MPC as without one.
    """

    def __init__(
        self,
        problem: TrackingProblem,
        model_params: Any,
        reference: Reference,
        spec: VehicleSpec,
        config: MPCConfig = MPCConfig(),
        name: str = "nnilqr",
        coverage: Coverage | None = None,
        ensemble: Sequence[MLPModel] | None = None,
    ) -> None:
        if problem.horizon_points != config.window_points:
            raise ValueError(
                f"MPC: the problem was built with horizon_points={problem.horizon_points}, "
                f"config.window_points is {config.window_points}; build it with the config's"
            )
        if problem.m != len(spec.control_names):
            raise ValueError(
                f"MPC: problem has {problem.m} commands, vehicle {spec.name!r} has "
                f"{len(spec.control_names)}"
            )
        if not math.isclose(problem.dt, spec.dt):
            raise ValueError(f"MPC: problem dt {problem.dt} differs from vehicle dt {spec.dt}")
        self.problem = problem
        #: the trained model's parameters; ``model_params`` are those the solver plans on
        #: (the adapted ones with ``config.adaptation``)
        self.trained_params = model_params
        self.model_params = model_params
        #: the online adaptation of the model's last layer (None unless config.adaptation)
        self.adapter: RLSAdapter | None = None
        if config.adaptation:
            activation = getattr(problem._kinematics.model_step, "activation", None)
            adapt_config = config.adaptation_config
            outputs = adaptation_outputs(config, spec)
            if outputs is not None:
                adapt_config = dataclasses.replace(adapt_config, outputs=outputs)
            try:
                weights, normalizer = model_params
                self.adapter = RLSAdapter(weights, normalizer, str(activation), adapt_config)
            except (TypeError, ValueError) as exc:
                raise ValueError(
                    f"MPC: MPCConfig.adaptation needs a learned MLP model "
                    f"(model_params = (weights, normalizer)): {exc}"
                ) from None
        #: the online yaw gain (None unless config.yaw_gain)
        self.yaw: YawGain | None = None
        if config.yaw_gain:
            kin = problem._kinematics
            if kin.family != "bicycle":
                raise ValueError(
                    f"MPC: MPCConfig.yaw_gain scales the kinematic bicycle's yaw rate; the "
                    f"{spec.name}'s problem is {kin.family!r} (its yaw rate is learned)"
                )
            self.yaw = YawGain(kin.wheelbase, memory=config.yaw_gain_memory)
        self.reference = reference
        self.spec = spec
        self.config = config
        self.name = name
        #: the model's training coverage: the OOD score of each step (None: no score)
        n_cov = problem._kinematics.model_dim + problem.m
        if coverage is not None and coverage.d != n_cov:
            raise ValueError(
                f"MPC: the coverage has {coverage.d} channels, the model's (x, u) {n_cov}"
            )
        self.coverage = coverage
        #: the ensemble's spread (None without two or more members: ``StepRecord.spread`` NaN)
        self.ensemble: EnsembleSpread | None = None
        if ensemble is not None and len(ensemble) > 1:
            self.ensemble = EnsembleSpread(ensemble)
            n_model = problem._kinematics.model_dim
            if (self.ensemble.n, self.ensemble.m) != (n_model, problem.m):
                raise ValueError(
                    f"MPC: the ensemble maps {self.ensemble.n} states x {self.ensemble.m} "
                    f"commands, the problem's model {n_model} x {problem.m}"
                )
        self._settings = config.settings
        #: the backend that solves (``config.backend``, or "jax" when the compiled kernel does
        #: not know the problem; ``backend_note`` then says why)
        self.backend = "jax"
        self.backend_note = ""
        self._numba: ilqr_numba.Solver | None = None
        if config.backend == "numba":
            try:
                self._numba = ilqr_numba.Solver(problem, self._settings)
                self._numba.model(model_params)  # packs and checks the model once
                self.backend = "numba"
            except ValueError as exc:
                self._numba, self.backend_note = None, str(exc)
        limit_lo, limit_hi = command_limits(config, spec)
        self.lower = np.maximum(problem.lower, limit_lo)
        self.upper = np.minimum(problem.upper, limit_hi)
        top = float(np.max(reference.table(max(reference.length / 2000, 0.05)).speed))
        travel = config.window_margin * config.horizon * spec.dt * max(top, 1.0)
        self.window_ds = max(travel / (config.window_points - 1), config.min_window_ds)
        self._offsets = np.arange(config.window_points) * self.window_ds
        self._needs_steer = "phi" in problem.state_names
        N, m = config.horizon, problem.m
        self._lower_N = jnp.broadcast_to(jnp.asarray(self.lower, jnp.float64), (N, m))
        self._upper_N = jnp.broadcast_to(jnp.asarray(self.upper, jnp.float64), (N, m))
        # validate the window/model once with concrete arrays; steps then skip the checks
        problem.make_params(self._window_table(0.0), model_params, check=True)
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self, s0: float | None = None) -> None:
        """Forget plans, projections, failures and a latched safe stop.

        Args:
            s0: arc length where the vehicle starts; the first projection searches near it
                (a recorded run returns to its start, so a global search there may pick the
                path's end). None: the first projection is global.
        """
        N, m = self.config.horizon, self.problem.m
        self.plan = np.tile(np.clip(np.zeros(m), self.lower, self.upper), (N, 1))
        self.mu = float(self._settings.mu_init)
        if s0 is not None and not math.isfinite(s0):
            raise ValueError(f"MPC.reset: s0 must be finite, got {s0}")
        self.s_prev: float | None = s0
        self._t_proj: float | None = None  # time of the last projection
        self.failures = 0
        self.guard = SafeStopGuard.from_config(self.spec, self.config)
        self.started = False
        self.u_last = np.clip(np.asarray(self.spec.safe_command, float), self.lower, self.upper)
        self._v_prev: float | None = None
        self._t_prev: float | None = None  # time of the last observation that was solved
        self.startup = StartupWait(self.config.startup_timeout)
        self._accel = 0.0
        self._ood = math.nan
        self._ood_warned = False
        self.model_params = self.trained_params
        self._adapt_prev: tuple[float, NDArray[np.float64]] | None = None
        if self.adapter is not None:
            self.adapter.reset()
        if self.yaw is not None:
            self.yaw.reset()

    # -- helpers --------------------------------------------------------------------------
    def _adapt(self, t: float, xm: NDArray[np.float64]) -> None:
        """Fit the step from the previous solved observation (its model state and the command
        emitted then, ``u_last``) to ``xm [n]`` at ``t``, when exactly one period passed
        between them; then plan on the adapted parameters."""
        if self.adapter is None:
            return
        prev = self._adapt_prev
        if prev is not None and abs(t - prev[0] - self.spec.dt) < 0.5 * self.spec.dt:
            if self.adapter.update(prev[1], self.u_last, xm):
                self.model_params = self.adapter.params
            elif self.adapter.deviation == 0.0:  # fallen back (or never moved): trained
                self.model_params = self.trained_params
        self._adapt_prev = (float(t), xm.copy())

    def _window_table(self, s0: float) -> NDArray[np.float64]:
        """The reference window ``[K, 6]`` (module docstring) ahead of arc length ``s0``."""
        return self.reference.sample_table(s0 + self._offsets)

    def _record(self, status: str, proj: Any, **kw: Any) -> StepRecord:
        base = dict(
            iterations=0,
            cost=math.nan,
            solve_ms=math.nan,
            fallback=False,
            safe_stop=False,
            s=math.nan if proj is None else float(proj.s),
            cross_track=math.nan if proj is None else float(proj.cross_track),
            heading_error=math.nan if proj is None else float(proj.heading_error),
            v_ref=math.nan if proj is None else float(proj.speed),
            ood=self._ood,
        )
        base.update(kw)
        return StepRecord(status=status, **base)

    @property
    def stopping(self) -> bool:
        """A safe stop is latched (:class:`SafeStopGuard`)."""
        return self.guard.stopping

    @stopping.setter
    def stopping(self, value: bool) -> None:
        if value:
            self.guard.latch(self.guard.cause or "safe_stop")
        else:
            self.guard.stopping, self.guard.cause = False, ""

    def _sent(self, u: ArrayLike) -> NDArray[np.float64]:
        """The command ``[m]`` the vehicle is sent for the planned ``u [m]``: with pedals,
        ``Pedals.command`` (what the model saw), else ``u``."""
        pedals = self.problem.pedals
        return np.asarray(u, float) if pedals is None else pedals.command_numpy(u)

    def _planned_last(self) -> NDArray[np.float64]:
        """The last sent command as the problem's ``u_prev`` (with pedals, in plan
        coordinates: ``Pedals.planned``)."""
        pedals = self.problem.pedals
        return self.u_last if pedals is None else pedals.planned(self.u_last)

    def _emit(self, u: ArrayLike) -> NDArray[np.float64]:
        lo, hi = self.lower, self.upper  # (np.minimum / np.maximum: np.clip, NaN kept, faster)
        u = self.guard.limit(np.minimum(np.maximum(np.asarray(u, float), lo), hi), self.u_last)
        u_safe, _ = sanitize_command(np.minimum(np.maximum(u, lo), hi), self.spec)
        self.u_last = u_safe
        return u_safe

    def _safe_stop(
        self, proj: Any, t0: float, status: str = "safe_stop", hold: bool = False
    ) -> tuple[NDArray, StepRecord]:
        """A safe-stop step for cause ``status``; ``hold``: no new cause, the latched stop's
        step (reported with the latest cause)."""
        if hold:
            status = self.guard.cause or status
        else:
            self.guard.latch(status)
        u = self._emit(safe_stop_command(self.u_last, self.spec))
        ms = (time.perf_counter() - t0) * 1e3
        return u, self._record(status, proj, safe_stop=True, solve_ms=ms)

    def _restart_cold(self) -> None:
        """After a resume: no plan, no failures, no speed history; the next solve is cold."""
        N, m = self.config.horizon, self.problem.m
        self.plan = np.tile(np.clip(np.zeros(m), self.lower, self.upper), (N, 1))
        self.mu = float(self._settings.mu_init)
        self.failures = 0
        self.started = False
        self._v_prev = self._t_prev = None
        self._accel = 0.0

    def _fallback(self, proj: Any, t0: float, status: str) -> tuple[NDArray, StepRecord]:
        if self.stopping:  # an unusable step while stopped: stay stopped, count again
            self.guard.interrupt()
            return self._safe_stop(proj, t0, hold=True)
        self.failures += 1
        if self.failures >= self.config.max_failures:
            return self._safe_stop(proj, t0)
        if self.started:  # plan[0] is the command for now; keep the rest for later
            u = self._emit(self._sent(self.plan[0]))
            self.plan = _shift(self.plan, 1)
            stop = False
        else:  # no plan yet: ease toward the safe command, without latching the stop
            u = self._emit(safe_stop_command(self.u_last, self.spec))
            stop = True
        ms = (time.perf_counter() - t0) * 1e3
        return u, self._record(status, proj, fallback=True, safe_stop=stop, solve_ms=ms)

    def _wait_for_fix(self, obs: Observation, t0: float) -> tuple[NDArray, StepRecord] | None:
        """Before the first finite pose (:class:`StartupWait`): the safe command, not counted
        as a failure; None when ``obs`` is not such a step."""
        status = self.startup.check(obs)
        if status is None:
            return None
        u = self._emit(safe_stop_command(self.u_last, self.spec))
        ms = (time.perf_counter() - t0) * 1e3
        return u, self._record(status, None, safe_stop=status == "no_fix_timeout", solve_ms=ms)

    def _ood_score(self, model_state: ArrayLike) -> float:
        """OOD score of (model state ``[n]``, last command ``[m]``); NaN without coverage.
        Warns once per run (after :meth:`reset`) when it first exceeds :data:`OOD_WARN_MARGIN`
        times the threshold."""
        if self.coverage is None:
            return math.nan
        score = self.coverage.score_one(np.asarray(model_state, float), self.u_last)
        if score > OOD_WARN_MARGIN * self.config.ood_threshold and not self._ood_warned:
            self._ood_warned = True
            warnings.warn(
                f"{self.name}: state/command outside the model's training coverage (OOD score "
                f"{score:.2f} > {self.config.ood_threshold:g}); policy {self.config.ood_policy}",
                RuntimeWarning,
                stacklevel=3,
            )
        return score

    # -- the step -------------------------------------------------------------------------
    def step(self, obs: Observation) -> tuple[NDArray[np.float64], StepRecord]:
        """One control period (module docstring). Returns ``(u [m], record)``."""
        t0 = time.perf_counter()
        self._ood = math.nan  # this step's score, once it has one
        waiting = self._wait_for_fix(obs, t0)
        if waiting is not None:
            return waiting
        if not obs.finite or (self._needs_steer and obs.steer is None):
            return self._fallback(None, t0, "invalid_observation")
        pose = np.asarray(obs.pose, dtype=np.float64)
        stale = self.guard.observe(pose, float(obs.model_state[0]))  # a hung estimator
        window = self.config.projection_window
        if self._t_proj is not None:  # progress bounded by the speed: no jump across a crossing
            elapsed = max(obs.t - self._t_proj, self.spec.dt)  # a period passes between steps
            window = progress_window(window, float(obs.model_state[0]), elapsed)
        try:
            proj = self.reference.project(
                pose[0], pose[1], pose[2], s_prev=self.s_prev, window=window
            )
        except (PathError, IndexError):  # a pose in another frame or unit: not ours to track
            return self._fallback(None, t0, "invalid_observation")
        self.s_prev = float(proj.s)
        self._t_proj = float(obs.t)
        self._ood = self._ood_score(obs.model_state)
        ood = self._ood > self.config.ood_threshold
        ood_stop = ood and self.config.ood_policy == "stop"
        if self.stopping:  # latched until reset, or until the cause is gone (config.resume)
            if not self.guard.may_resume(proj, ok=not (stale or ood_stop)):
                return self._safe_stop(proj, t0, hold=True)
            self._restart_cold()
        if ood_stop:
            return self._safe_stop(proj, t0, "ood_stop")
        if stale:
            return self._safe_stop(proj, t0, "stale_pose")
        if self.guard.off_path(proj):  # |cross-track| or |heading error| past the limits
            return self._safe_stop(proj, t0)

        xm = np.asarray(obs.model_state, dtype=np.float64)
        self._adapt(float(obs.t), xm)  # the adapted model for this solve
        v = float(xm[0])
        periods = 1
        if self._t_prev is not None and obs.t > self._t_prev:
            elapsed = obs.t - self._t_prev
            periods = max(round(elapsed / self.spec.dt), 1)
        else:
            elapsed = self.spec.dt
        if self._v_prev is not None:
            self._accel = 0.7 * self._accel + 0.3 * (v - self._v_prev) / elapsed
        self._v_prev = v
        self._t_prev = float(obs.t)
        if periods > 1 and self.started:  # a live loop skipped measurements: catch the plan up
            self.plan = _shift(self.plan, min(periods - 1, self.config.horizon))
        point = np.array(
            [proj.s, proj.x_ref, proj.y_ref, proj.heading_ref, proj.curvature, proj.speed],
            dtype=np.float64,
        )
        window = self._window_table(point[0])
        if ood and self.config.ood_policy == "slow":  # the speed columns of point and window
            point[5] *= self.config.ood_slow_factor
            window[:, 5] *= self.config.ood_slow_factor
        if self.config.risk_weight > 0.0 and self.ensemble is not None:  # config: risk_weight
            u_now = self._sent(self.plan[0]) if self.started else self.u_last
            risk = self.config.risk_weight * self.ensemble(xm, u_now)
            if math.isfinite(risk):
                point[5] /= 1.0 + risk
                window[:, 5] /= 1.0 + risk
        if abs(v) < self.config.launch_speed:  # leaving rest (config: launch_speed)
            launch_floor(point, window, self.config.launch_speed)
        steer = 0.0 if obs.steer is None else float(obs.steer)
        gain = 1.0 if self.yaw is None else self.yaw.update(obs.t, pose[2], v, steer)
        U0 = self.plan
        u_prev = self._planned_last()
        repeats = 1 if self.started else self.config.cold_start_solves
        out = None
        iterations = 0
        for _ in range(repeats):
            if self._numba is not None:  # the compiled CPU kernel (ilqr_numba)
                out = self._numba.step(
                    pose, xm, point, steer, self._accel, u_prev, float(obs.lever), window,
                    self.model_params, U0, self.mu, self.lower, self.upper, gain,
                )  # fmt: skip
            else:
                out = jax.device_get(
                    fused_step(
                        self.problem,
                        self._settings,
                        pose,
                        xm,
                        point,
                        steer,
                        self._accel,
                        u_prev,
                        float(obs.lever),
                        window,
                        self.model_params,
                        U0,
                        self.mu,
                        self._lower_N,
                        self._upper_N,
                        gain,
                    )
                )
            status = ilqr.Status(int(out.status))
            iterations += int(out.iterations)
            if status not in USABLE:
                break
            U0 = out.U
            self.mu = min(float(out.mu), self.config.mu_carry_max)
        assert out is not None
        cost = float(out.cost)
        if status not in USABLE or not math.isfinite(cost):
            self.mu = float(self._settings.mu_init)
            return self._fallback(proj, t0, status.name.lower())
        # plans stay on the pedal line (one pedal); the next warm start is the plan shifted
        if self._numba is not None:
            U, shifted = self._numba.finish(out.U)
        else:
            U = np.asarray(out.U)
            if self.problem.pedals is not None:
                U = self.problem.pedals.project_numpy(U)
            shifted = _shift(U, 1)
        self.failures = 0
        self.started = True
        u = self._emit(self._sent(U[0]))
        self.plan = shifted
        spread = math.nan if self.ensemble is None else self.ensemble(xm, u)
        ms = (time.perf_counter() - t0) * 1e3
        return u, self._record(
            status.name.lower(), proj, iterations=iterations, cost=cost, solve_ms=ms,
            spread=spread, yaw_gain=math.nan if self.yaw is None else gain,
        )  # fmt: skip


def adaptation_outputs(config: MPCConfig, spec: VehicleSpec) -> tuple[int, ...] | None:
    """The model outputs ``config.adaptation_outputs`` names, as indices into the vehicle's
    model states (None: all adapt).

    Raises:
        ValueError: a name that is none of the vehicle's model states.
    """
    if config.adaptation_outputs is None:
        return None
    unknown = sorted(set(config.adaptation_outputs) - set(spec.state_names))
    if unknown:
        raise ValueError(
            f"MPCConfig.adaptation_outputs: {unknown} not among the {spec.name}'s model states "
            f"{spec.state_names}"
        )
    return tuple(spec.state_names.index(n) for n in config.adaptation_outputs)


def command_limits(
    config: MPCConfig, spec: VehicleSpec
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The command bounds the MPC plans within: the vehicle's, tightened by
    ``config.command_lower`` / ``command_upper``. Returns ``(lower [m], upper [m])``.

    Raises:
        ValueError: a limit with another number of entries than the vehicle has commands, one
            outside the vehicle's bounds, or one that excludes the safe command (a safe stop
            must stay possible), naming the setting and the command.
    """
    lo = np.asarray(spec.lower_array, dtype=np.float64).copy()
    hi = np.asarray(spec.upper_array, dtype=np.float64).copy()
    safe = np.asarray(spec.safe_command, dtype=np.float64)
    names = spec.control_names
    for name, limit, out in (("command_lower", config.command_lower, lo),
                             ("command_upper", config.command_upper, hi)):  # fmt: skip
        if limit is None:
            continue
        if len(limit) != len(names):
            raise ValueError(
                f"MPCConfig.{name}: {len(limit)} entries, the {spec.name} has {len(names)} "
                f"commands {names}"
            )
        for j, value in enumerate(limit):
            b_lo, b_hi = float(spec.lower_array[j]), float(spec.upper_array[j])
            tol = 1e-4 * max(1.0, abs(b_lo), abs(b_hi))  # a bound copied at 4-5 digits
            value = min(max(value, b_lo), b_hi) if b_lo - tol <= value <= b_hi + tol else value
            if not b_lo <= value <= b_hi:
                raise ValueError(
                    f"MPCConfig.{name}: {names[j]} = {value:g} lies outside the {spec.name}'s "
                    f"bounds [{b_lo:g}, {b_hi:g}]"
                )
            out[j] = value
    for j in range(len(names)):
        if not lo[j] <= safe[j] <= hi[j]:
            raise ValueError(
                f"MPCConfig command limits: {names[j]} in [{lo[j]:g}, {hi[j]:g}] excludes the "
                f"{spec.name}'s safe command {safe[j]:g} (a safe stop must stay possible)"
            )
    return lo, hi


def launch_floor(point: NDArray[np.float64], window: NDArray[np.float64], speed: float) -> None:
    """Floor the reference speed where it rises ahead, in place (``MPCConfig.launch_speed``).

    Args:
        point: ``[6]`` the projected reference point ``(s, x, y, heading, curvature, speed)``.
        window: ``[W, 6]`` the reference window ahead, rows ordered by arc length, same
            columns.
        speed: m/s, the floor (> 0).

    The rows up to the window's fastest (and the point) get ``max(v, min(speed, fastest))``;
    the rows after it, where the reference slows, keep their speeds, so a stop ahead is never
    raised. A window whose speeds fall from its first row is left unchanged.
    """
    v = window[:, 5]
    peak = int(np.argmax(v))
    floor = min(float(speed), float(v[peak]))
    if peak == 0 or not floor > 0.0:
        return
    np.maximum(v[: peak + 1], floor, out=v[: peak + 1])
    point[5] = max(float(point[5]), floor)


def _shift(U: NDArray[np.float64], steps: int) -> NDArray[np.float64]:
    """``U [N, m]`` advanced ``steps`` periods, the last command repeated (numpy, no dispatch)."""
    U = np.asarray(U, dtype=np.float64)
    steps = min(max(int(steps), 0), U.shape[0])
    return np.concatenate([U[steps:], np.repeat(U[-1:], steps, axis=0)])
