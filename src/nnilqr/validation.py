"""Validation of a learned dynamics model beside its baselines, on held-out or new data.

Three one-step models are compared on the same pairs:

- ``mlp``: the learned :class:`~nnilqr.dynamics.MLPModel`;
- ``arx``: the linear ARX model ``x_{t+1} = A x_t + B u_t + c`` fitted by least squares on the
  same training rows (stored in the model file by :func:`nnilqr.dynamics.fit`);
- ``persistence``: ``x_{t+1} = x_t``.

Metrics, per output (state):

- ``one_step_rmse``: RMSE of the one-step prediction over every pair;
- ``rollout_1s_rmse``, ``rollout_3s_rmse``: open-loop rollouts of ``H = round(T / dt)`` steps
  started from a logged state, driven by the logged commands and fed back the model's own
  predictions; the RMSE is taken over every predicted step ``1..H`` of every rollout against
  the logged states. A rollout starts at a row with at least ``H`` rows ahead in its segment;
  starts are subsampled evenly to at most ``max_starts``. Rollouts are batched with
  ``vmap`` over starts and ``lax.scan`` over steps. When no segment is long enough the value is
  ``nan`` (``None`` in JSON) and the table says so.

:func:`leave_one_session_out` trains on all sessions but one and validates on the held-out
one, for each session (:func:`loso_table` prints the result).

:func:`validate_adaptation` compares the rollouts of the trained model with those of the model
whose last layer is fitted online (:mod:`nnilqr.adaptation`) on the log's past only.

Imports only :mod:`nnilqr.dynamics` and :mod:`nnilqr.adaptation` of the package.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike, NDArray

from nnilqr.adaptation import AdaptationConfig, AdaptationStats, RLSAdapter
from nnilqr.dynamics import (
    ArxModel,
    FitConfig,
    MLPModel,
    _check_pairs,
    fit,
    fit_arx,
    mlp_apply,
)

__all__ = [
    "METRICS",
    "MODELS",
    "AdaptationResult",
    "ArxModel",
    "SessionFold",
    "SpreadTable",
    "ValidationTable",
    "adaptation_table",
    "adapted_parameters",
    "ensemble_spread",
    "fit_arx",
    "hindsight_parameters",
    "leave_one_session_out",
    "loso_table",
    "persistence_predict",
    "rollout",
    "rollout_starts",
    "validate",
    "validate_adaptation",
]

MODELS = ("mlp", "arx", "persistence")
"""Model keys in every table."""


def persistence_predict(x: ArrayLike, u: ArrayLike) -> jax.Array:
    """The persistence baseline: ``x [n] (or [B, n]), u -> x``."""
    del u
    return jnp.asarray(x)


def rollout(
    predict: Callable[[jax.Array, jax.Array], jax.Array], x0: ArrayLike, U: ArrayLike
) -> jax.Array:
    """Open-loop rollouts of a one-step model, batched over starts.

    Args:
        predict: one-step model ``(x [n], u [m]) -> [n]`` (traceable by JAX).
        x0: initial states ``[S, n]``.
        U: commands ``[S, H, m]``.

    Returns:
        predicted states ``[S, H, n]``: entry ``j`` is the state after command ``U[:, j]``.
    """

    def one(x, us):
        def step(xx, uu):
            xn = predict(xx, uu)
            return xn, xn

        return jax.lax.scan(step, x, us)[1]

    return jax.vmap(one)(jnp.asarray(x0), jnp.asarray(U))


def rollout_starts(segment: ArrayLike, horizon: int, max_starts: int | None) -> NDArray[np.int64]:
    """Rows from which ``horizon`` rows of the same segment follow (the start included).

    Args:
        segment: segment id per row ``[K]`` (rows in time order; a segment is a run of equal ids).
        horizon: rollout length ``H`` in steps (>= 1).
        max_starts: keep at most this many, evenly spaced (``None``: all).

    Returns:
        start rows ``[S]`` (sorted).
    """
    seg = np.asarray(segment)
    if horizon < 1:
        raise ValueError(f"rollout_starts: horizon must be >= 1, got {horizon}")
    K = seg.shape[0]
    # run id of every row: consecutive equal ids form one run
    run = np.concatenate([[0], np.cumsum(np.diff(seg) != 0)])
    ok = np.zeros(K, dtype=bool)
    if K >= horizon:
        ok[: K - horizon + 1] = run[horizon - 1 :] == run[: K - horizon + 1]
    starts = np.flatnonzero(ok)
    if max_starts is not None and starts.size > max_starts:
        pick = np.unique(np.round(np.linspace(0, starts.size - 1, max_starts)).astype(np.int64))
        starts = starts[pick]
    return starts.astype(np.int64)


@jax.jit
def _mlp_rollout(model: MLPModel, X0: jax.Array, U: jax.Array) -> jax.Array:
    """MLP rollouts ``[S, H, n]``; the model is a pytree argument, so the compiled function is
    reused for every model of the same architecture and data shapes."""
    return rollout(model.predict, X0, U)


@jax.jit
def _arx_rollout(A: jax.Array, B: jax.Array, c: jax.Array, X0: jax.Array, U: jax.Array):
    """ARX rollouts ``[S, H, n]``."""
    return rollout(lambda x, u: A @ x + B @ u + c, X0, U)


METRICS = ("one_step_rmse", "rollout_1s_rmse", "rollout_3s_rmse")
"""Metric keys of the default table (horizons 1 s and 3 s)."""


def _metric_key(seconds: float) -> str:
    return f"rollout_{seconds:g}s_rmse"


@dataclass(frozen=True)
class ValidationTable:
    """RMSE per output, metric and model.

    Attributes:
        output_names: the ``n`` outputs (states).
        values: ``{metric: {model: [n] RMSE}}``; ``nan`` where not computable.
        n_pairs: pairs used for the one-step metric.
        n_starts: rollout starts used per metric key.
        horizon_steps: rollout steps per metric key.
        dt: sample period (s).
        units: units of the outputs (may be empty).
        label: free text shown as the table title (data set, split).
    """

    output_names: tuple[str, ...]
    values: dict[str, dict[str, NDArray[np.float64]]]
    n_pairs: int
    n_starts: dict[str, int]
    horizon_steps: dict[str, int]
    dt: float
    units: tuple[str, ...] = ()
    label: str = ""
    metrics: tuple[str, ...] = field(default=METRICS)

    def improvement(self, metric: str, baseline: str = "arx") -> NDArray[np.float64]:
        """MLP improvement over ``baseline`` in percent, ``100 (b - mlp) / b``, ``[n]``;
        ``nan`` where the baseline is exact (RMSE below 1e-12, or below 1e-9 of persistence's
        or the MLP's), as ARX is on a channel that is a delayed command by construction."""
        b = self.values[metric][baseline]
        mlp = self.values[metric]["mlp"]
        scale = np.maximum(self.values[metric]["persistence"], np.nan_to_num(mlp))
        floor = np.maximum(1e-9 * scale, 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(b > floor, 100.0 * (b - mlp) / b, np.nan)

    def to_json(self) -> dict[str, dict[str, dict[str, float | None]]]:
        """JSON-ready dict ``{output: {metric: {"mlp", "arx", "persistence"}}}`` (``None`` for
        a value that could not be computed)."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            name: {
                metric: {mdl: num(self.values[metric][mdl][i]) for mdl in MODELS}
                for metric in self.metrics
            }
            for i, name in enumerate(self.output_names)
        }

    def info(self) -> dict[str, Any]:
        """Context of the figures: pairs, starts, horizons, dt, label, improvements (%)."""
        return {
            "label": self.label,
            "dt": self.dt,
            "n_pairs": self.n_pairs,
            "n_starts": dict(self.n_starts),
            "horizon_steps": dict(self.horizon_steps),
            "improvement_over_arx_percent": {
                name: {
                    m: (None if not math.isfinite(v) else float(v))
                    for m, v in ((m, self.improvement(m)[i]) for m in self.metrics)
                }
                for i, name in enumerate(self.output_names)
            },
        }

    def dumps(self) -> str:
        """:meth:`to_json` as a JSON string."""
        return json.dumps(self.to_json(), indent=2)

    def rich_table(self):  # -> rich.table.Table
        """A rich table: one row per output and metric, RMSE per model and the MLP's
        improvement over ARX and over persistence in percent."""
        from rich.markup import escape
        from rich.table import Table

        title = self.label or "validation"
        t = Table(title=f"{title} ({self.n_pairs} pairs, dt {self.dt:g} s)")
        for col in ("output", "metric", "starts", *MODELS, "MLP vs ARX", "MLP vs persist."):
            t.add_column(col, justify="left" if col in ("output", "metric") else "right")
        for i, name in enumerate(self.output_names):
            unit = escape(f" [{self.units[i]}]") if self.units else ""
            for metric in self.metrics:
                vals = [self.values[metric][mdl][i] for mdl in MODELS]
                best = np.nanargmin(vals) if np.isfinite(vals).any() else -1
                cells = [
                    ("n/a" if not math.isfinite(v) else f"{v:.4f}")
                    if j != best
                    else f"[bold green]{v:.4f}[/]"
                    for j, v in enumerate(vals)
                ]
                imp = [self.improvement(metric, b)[i] for b in ("arx", "persistence")]
                starts = self.n_starts.get(metric, self.n_pairs)
                t.add_row(
                    name + unit,
                    metric,
                    str(starts),
                    *cells,
                    *("n/a" if not math.isfinite(v) else f"{v:+.1f} %" for v in imp),
                )
        return t

    def print(self, console: Any = None) -> None:
        """Print :meth:`rich_table` to ``console`` (a rich Console; default stdout)."""
        from rich.console import Console

        (console or Console()).print(self.rich_table())


def validate(
    model: MLPModel,
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    segment: ArrayLike,
    dt: float | None = None,
    arx: ArxModel | None = None,
    *,
    horizons: Sequence[float] = (1.0, 3.0),
    max_starts: int | None = 2000,
    state_names: Sequence[str] | None = None,
    label: str = "",
) -> ValidationTable:
    """One-step and open-loop rollout RMSE of the MLP, ARX and persistence on pairs.

    Args:
        model: the learned model.
        x: states ``[K, n]`` (rows in time order); u: commands ``[K, m]``;
        x_next: next states ``[K, n]``; pairs never span a segment break and consecutive rows
            of one segment are consecutive samples (``x_next[k] == x[k + 1]``).
        segment: segment id per row ``[K]``.
        dt: sample period of the data (s); must match ``model.dt`` (default: ``model.dt``).
        arx: the ARX baseline; default ``model.arx`` (the one stored at training time).
        horizons: rollout horizons in seconds (default 1 s and 3 s).
        max_starts: at most this many rollout starts per horizon, evenly spaced.
        state_names: names of the data's states, checked against the model's when given.
        label: table title.

    Returns:
        the :class:`ValidationTable`.
    """
    x, u, y, seg = _check_pairs(x, u, x_next, segment)
    if x.shape[1] != model.n or u.shape[1] != model.m:
        raise ValueError(
            f"validate: data has n={x.shape[1]} states and m={u.shape[1]} commands, the model "
            f"{model.n} ({', '.join(model.state_names)}) and {model.m} "
            f"({', '.join(model.control_names)})"
        )
    if state_names is not None and tuple(state_names) != model.state_names:
        raise ValueError(
            f"validate: data states {tuple(state_names)} differ from the model's "
            f"{model.state_names}"
        )
    dt = model.dt if dt is None else float(dt)
    if not math.isclose(dt, model.dt, rel_tol=1e-3):
        raise ValueError(f"validate: data dt {dt} s differs from the model's dt {model.dt} s")
    if arx is None:
        arx = model.arx
    if arx is None:
        raise ValueError(
            "validate: the model carries no ARX baseline; "
            "pass arx=fit_arx(...) on its training data"
        )
    if arx.A.shape[0] != model.n or arx.B.shape[1] != model.m:
        raise ValueError(f"validate: ARX shapes {arx.A.shape}, {arx.B.shape} do not fit the model")

    values: dict[str, dict[str, NDArray[np.float64]]] = {}
    n_starts: dict[str, int] = {}
    steps: dict[str, int] = {}

    def rmse(pred: ArrayLike, ref: NDArray[np.float64]) -> NDArray[np.float64]:
        err = np.asarray(pred) - ref
        return np.sqrt(np.mean(err.reshape(-1, err.shape[-1]) ** 2, axis=0))

    values["one_step_rmse"] = {
        "mlp": rmse(model.predict(x, u), y),
        "arx": rmse(x @ arx.A.T + u @ arx.B.T + arx.c, y),
        "persistence": rmse(x, y),
    }
    metrics = ["one_step_rmse"]
    for T in horizons:
        key = _metric_key(T)
        metrics.append(key)
        H = max(1, round(T / dt))
        steps[key] = H
        starts = rollout_starts(seg, H, max_starts)
        n_starts[key] = int(starts.size)
        if starts.size == 0:
            values[key] = {name: np.full(model.n, np.nan) for name in MODELS}
            continue
        idx = starts[:, None] + np.arange(H)[None, :]
        X0, U, Y = x[starts], u[idx], y[idx]
        values[key] = {
            "mlp": rmse(_mlp_rollout(model, X0, U), Y),
            "arx": rmse(_arx_rollout(arx.A, arx.B, arx.c, X0, U), Y),
            "persistence": rmse(np.broadcast_to(X0[:, None, :], Y.shape), Y),
        }
    return ValidationTable(
        output_names=model.state_names,
        values=values,
        n_pairs=int(x.shape[0]),
        n_starts=n_starts,
        horizon_steps=steps,
        dt=dt,
        units=model.state_units,
        label=label,
        metrics=tuple(metrics),
    )


@dataclass(frozen=True)
class SessionFold:
    """One fold of :func:`leave_one_session_out`.

    Attributes:
        session: the held-out session's label.
        train_pairs, test_pairs: pairs trained on (all other sessions) and validated on.
        table: the :class:`ValidationTable` on the held-out session.
        model: the model trained without it.
    """

    session: str
    train_pairs: int
    test_pairs: int
    table: ValidationTable
    model: MLPModel

    def to_json(self) -> dict[str, Any]:
        """JSON-ready: session, pair counts, the table and its info."""
        return {
            "session": self.session,
            "train_pairs": self.train_pairs,
            "test_pairs": self.test_pairs,
            "table": self.table.to_json(),
            "info": self.table.info(),
        }


def leave_one_session_out(
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    segment: ArrayLike,
    session: ArrayLike,
    labels: Sequence[str],
    *,
    state_names: Sequence[str],
    control_names: Sequence[str],
    dt: float,
    state_units: Sequence[str] = (),
    control_units: Sequence[str] = (),
    t: ArrayLike | None = None,
    config: FitConfig = FitConfig(),
    horizons: Sequence[float] = (1.0, 3.0),
    progress: Callable[[str], None] | None = None,
) -> list[SessionFold]:
    """Leave-one-session-out validation: for each session, fit on all the others (the same
    :func:`~nnilqr.dynamics.fit` as training, its own early-stopping split and ARX baseline)
    and validate on the held-out session.

    Args:
        x: ``[K, n]``; u: ``[K, m]``; x_next: ``[K, n]``; segment: ``[K]`` as for
            :func:`validate`.
        session: ``[K]`` int session id of each pair, an index into ``labels``.
        labels: the session labels (sessions with no pairs are skipped).
        state_names, control_names, dt, state_units, control_units, t, config: passed to
            :func:`~nnilqr.dynamics.fit`.
        horizons: rollout horizons of the tables (s).
        progress: called with a line of text before each fold.

    Returns:
        one :class:`SessionFold` per session that has pairs, in label order.

    Raises:
        ValueError: fewer than two sessions with pairs.
    """
    x, u, y, seg = _check_pairs(x, u, x_next, segment)
    ses = np.asarray(session, dtype=np.int64)
    if ses.shape != (x.shape[0],):
        raise ValueError(f"leave_one_session_out: session {ses.shape} must be [{x.shape[0]}]")
    tt = None if t is None else np.asarray(t, dtype=np.float64)
    present = [i for i in range(len(labels)) if np.any(ses == i)]
    if len(present) < 2:
        raise ValueError(
            f"leave_one_session_out: needs at least two sessions with data, got {len(present)} "
            f"({list(labels)})"
        )
    folds = []
    for i in present:
        test, train = ses == i, ses != i
        if progress is not None:
            progress(f"session {labels[i]!r}: training on {int(train.sum())} pairs of the others")
        model, _ = fit(
            x[train], u[train], y[train], seg[train],
            state_names=state_names, control_names=control_names, dt=dt,
            state_units=state_units, control_units=control_units,
            t=None if tt is None else tt[train], config=config, progress=False,
        )  # fmt: skip
        table = validate(
            model, x[test], u[test], y[test], seg[test], dt, horizons=horizons,
            label=f"held-out session {labels[i]}",
        )  # fmt: skip
        folds.append(SessionFold(str(labels[i]), int(train.sum()), int(test.sum()), table, model))
    return folds


def loso_table(folds: Sequence[SessionFold], title: str = "leave-one-session-out"):  # -> Table
    """A rich table: one row per held-out session and output, rollout RMSE (units in the
    header) of MLP, ARX and persistence at each horizon and the MLP/ARX ratio."""
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=title)
    first = folds[0].table
    keys = [m for m in first.metrics if m != "one_step_rmse"]
    for col in ("session", "pairs", "output"):
        t.add_column(col, justify="left" if col != "pairs" else "right")
    for key in keys:
        h = key.removeprefix("rollout_").removesuffix("_rmse")
        for mdl in MODELS:
            t.add_column(f"{h} {mdl}", justify="right")
        t.add_column(f"{h} MLP/ARX", justify="right")
    for f in folds:
        tab = f.table
        for i, name in enumerate(tab.output_names):
            unit = escape(f" [{tab.units[i]}]") if tab.units else ""
            cells = []
            for key in keys:
                vals = [float(tab.values[key][mdl][i]) for mdl in MODELS]
                cells += ["n/a" if not math.isfinite(v) else f"{v:.4f}" for v in vals]
                exact = not vals[1] > 1e-9 * max(vals[2], 1e-300)  # as improvement()
                r = math.nan if exact else vals[0] / vals[1]
                cells.append(
                    ("n/a (ARX exact)" if exact else "n/a") if not math.isfinite(r) else f"{r:.2f}"
                )
            t.add_row(f.session, str(f.test_pairs), name + unit, *cells)
    t.caption = "rollout RMSE on each held-out session of a model trained on all the others"
    return t


# --------------------------------------------------------------------------------------------
# Online adaptation, evaluated on past data only
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("activation",))
def _adapted_rollout(
    hidden: Any,
    normalizer: Any,
    W: jax.Array,
    b: jax.Array,
    lin: jax.Array,
    X0: jax.Array,
    U: jax.Array,
    activation: str,
) -> jax.Array:
    """Rollouts ``[S, H, n]`` from ``X0 [S, n]`` under ``U [S, H, m]``, start ``s`` with its
    own last layer ``W [S, h, n]``, ``b [S, n]`` and skip term ``lin [S, n+m, n]``."""

    def one(W1, b1, lin1, x0, us):
        nm = dataclasses.replace(normalizer, linear=lin1)
        weights = (*hidden, (W1, b1))

        def step(xx, uu):
            xn = mlp_apply(weights, nm, xx, uu, activation=activation)
            return xn, xn

        return jax.lax.scan(step, x0, us)[1]

    return jax.vmap(one)(W, b, lin, X0, U)


def adapted_parameters(
    adapter: RLSAdapter,
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    starts: ArrayLike,
    session: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], list[AdaptationStats]]:
    """Walk a log in time and return the adapter's parameters at each start, from the past only.

    Row ``k`` is the step ``(x_k, u_k) -> x_next_k``; it becomes known one period after row
    ``k``, so the parameters used from start row ``t`` have been fitted on rows ``k < t`` only:
    at row ``t`` the parameters are first read (when ``t`` is a start) and only then row ``t`` is
    fitted. Non-finite rows are skipped by the adapter's guard (counted). The adapter is
    :meth:`~nnilqr.adaptation.RLSAdapter.reset` at the first row and where ``session``
    changes (a new drive starts from the trained model).

    Args:
        adapter: the :class:`~nnilqr.adaptation.RLSAdapter` (reset here).
        x: states ``[K, n]`` (rows in time order); u: ``[K, m]``; x_next: ``[K, n]``.
        starts: the rows ``[S]`` whose parameters are wanted (sorted or not).
        session: optional ``[K]`` session id per row.

    Returns:
        ``(theta [S, p, n], stats)``: the parameters at each start (in the order of
        ``starts``) and the adapter's counters of each session, in order of appearance.
    """
    x = np.asarray(x, np.float64)
    u = np.asarray(u, np.float64)
    y = np.asarray(x_next, np.float64)
    K = x.shape[0]
    if x.ndim != 2 or u.ndim != 2 or y.shape != x.shape or u.shape[0] != K:
        raise ValueError(
            f"adapted_parameters: expected x [K, n], u [K, m], x_next [K, n]; got {x.shape}, "
            f"{u.shape}, {y.shape}"
        )
    st = np.asarray(starts, dtype=np.int64)
    if st.size and (st.min() < 0 or st.max() >= K):
        raise ValueError(f"adapted_parameters: starts must lie in [0, {K}), got {st.min()}..")
    ses = np.zeros(K, np.int64) if session is None else np.asarray(session, np.int64)
    if ses.shape != (K,):
        raise ValueError(f"adapted_parameters: session {ses.shape} must be [{K}]")
    with np.errstate(invalid="ignore", over="ignore"):
        Phi = adapter.features(x, u)  # [K, p]; the hidden layers are not adapted
        R = adapter.target(x, u, y)  # [K, n]
    order = np.argsort(st, kind="stable")
    out = np.empty((st.size, adapter.p, adapter.n))
    stats: list[AdaptationStats] = []
    j = 0
    adapter.reset()
    for k in range(K):
        if k > 0 and ses[k] != ses[k - 1]:
            stats.append(adapter.stats)
            adapter.reset()
        while j < st.size and st[order[j]] == k:  # read before row k is fitted
            out[order[j]] = adapter.theta
            j += 1
        adapter.update_whitened(Phi[k], R[k])
    stats.append(adapter.stats)
    return out, stats


def hindsight_parameters(
    adapter: RLSAdapter,
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    session: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """The constant parameters of each session fitted on all of its steps (past and future).

    The ridge solution ``argmin |Phi theta - R|^2 + |theta - theta_0|^2 / prior_variance`` of
    the adapter's features and targets (what :class:`~nnilqr.adaptation.RLSAdapter` reaches
    without forgetting), over the rows of the session that are finite and whose one-step
    residual at the trained parameters is at most ``max_residual``. It sees the future, so it is
    no forecast: it bounds what the adapted parameterization can explain of a log's error, and
    tells an estimator that adapts too slowly or too noisily from parameters that cannot
    represent the error at all.

    Args:
        adapter: the :class:`~nnilqr.adaptation.RLSAdapter` (its features, prior and bounds).
        x: states ``[K, n]``; u: ``[K, m]``; x_next: ``[K, n]``.
        session: optional ``[K]`` session id per row.

    Returns:
        ``theta [K, p, n]``: the parameters of each row's session.
    """
    x = np.asarray(x, np.float64)
    u = np.asarray(u, np.float64)
    y = np.asarray(x_next, np.float64)
    K = x.shape[0]
    ses = np.zeros(K, np.int64) if session is None else np.asarray(session, np.int64)
    with np.errstate(invalid="ignore", over="ignore"):
        Phi = adapter.features(x, u)  # [K, p]
        R = adapter.target(x, u, y)  # [K, n]
        ok = np.isfinite(Phi).all(axis=1) & np.isfinite(R).all(axis=1)
        ok &= np.max(np.abs(R - Phi @ adapter.theta0), axis=1) <= adapter.config.max_residual
    L0 = np.eye(adapter.p) / adapter.config.prior_variance
    out = np.empty((K, adapter.p, adapter.n))
    for s in np.unique(ses):
        rows = ses == s
        F, T = Phi[rows & ok], R[rows & ok]
        theta = np.linalg.solve(L0 + F.T @ F, L0 @ adapter.theta0 + F.T @ T)
        if not np.isfinite(theta).all():  # as the adapter's guard: back to the trained ones
            theta = adapter.theta0
        dev = adapter.config.max_deviation
        out[rows] = np.clip(theta, adapter.theta0 - dev, adapter.theta0 + dev)
    return out


@dataclass(frozen=True)
class AdaptationResult:
    """Rollout RMSE with and without online adaptation on one log (or session).

    Attributes:
        label: the log or session.
        output_names: the ``n`` outputs; units: their units (may be empty).
        horizon_steps: rollout steps per metric key (``rollout_1s_rmse``, ...).
        n_starts: rollout starts per metric key.
        fixed: ``{metric: [n] RMSE}`` of the trained model.
        adapted: ``{metric: [n] RMSE}`` of the model adapted on the past of each start.
        stats: the adapter's counters (summed over the sessions of the log).
        config: the adaptation settings used.
        hindsight: ``{metric: [n] RMSE}`` with the constant parameters fitted on the whole
            session (:func:`hindsight_parameters`): not a forecast, the bound of what the
            adapted parameters can explain (empty when not computed).
    """

    label: str
    output_names: tuple[str, ...]
    units: tuple[str, ...]
    horizon_steps: dict[str, int]
    n_starts: dict[str, int]
    fixed: dict[str, NDArray[np.float64]]
    adapted: dict[str, NDArray[np.float64]]
    stats: AdaptationStats
    config: AdaptationConfig
    hindsight: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    def change(self, metric: str) -> NDArray[np.float64]:
        """Relative RMSE change of adaptation, ``100 (adapted - fixed) / fixed`` % ``[n]``
        (negative: adaptation helps)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return 100.0 * (self.adapted[metric] - self.fixed[metric]) / self.fixed[metric]

    def hindsight_change(self, metric: str) -> NDArray[np.float64]:
        """Relative RMSE change with the whole-session parameters, % ``[n]`` (nan when not
        computed)."""
        if metric not in self.hindsight:
            return np.full(len(self.output_names), np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            return 100.0 * (self.hindsight[metric] - self.fixed[metric]) / self.fixed[metric]

    def to_json(self) -> dict[str, Any]:
        """JSON-ready: ``{label, outputs: {name: {metric: {fixed, adapted, change_percent}}},
        n_starts, horizon_steps, adapter, config}`` (``None`` where not computable)."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "label": self.label,
            "outputs": {
                name: {
                    m: {
                        "fixed": num(self.fixed[m][i]),
                        "adapted": num(self.adapted[m][i]),
                        "change_percent": num(self.change(m)[i]),
                        "hindsight": num(self.hindsight[m][i]) if m in self.hindsight else None,
                        "hindsight_change_percent": num(self.hindsight_change(m)[i]),
                    }
                    for m in self.fixed
                }
                for i, name in enumerate(self.output_names)
            },
            "units": list(self.units),
            "n_starts": dict(self.n_starts),
            "horizon_steps": dict(self.horizon_steps),
            "adapter": self.stats.to_dict(),
            "config": dict(self.config.__dict__),
        }


def validate_adaptation(
    model: MLPModel,
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    segment: ArrayLike,
    session: ArrayLike | None = None,
    *,
    config: AdaptationConfig = AdaptationConfig(),
    horizons: Sequence[float] = (1.0, 3.0),
    max_starts: int | None = 2000,
    label: str = "",
    hindsight: bool = True,
) -> AdaptationResult:
    """Open-loop rollout RMSE of the trained model and of the model adapted online.

    The log is walked in time (:func:`adapted_parameters`): the rollout from row ``t`` uses
    the last layer fitted by recursive least squares on the rows before ``t`` only, so no
    figure sees the future. Rollouts and RMSE are those of :func:`validate` (same starts,
    driven by the logged commands), for the trained and the adapted parameters.

    Args:
        model: the learned model.
        x: ``[K, n]`` (rows in time order); u: ``[K, m]``; x_next: ``[K, n]``; segment: ``[K]``
            as for :func:`validate`.
        session: optional ``[K]`` session ids: the adaptation starts again from the trained
            model at each new session.
        config: the :class:`~nnilqr.adaptation.AdaptationConfig`.
        horizons: rollout horizons, s.
        max_starts: at most this many starts per horizon, evenly spaced.
        label: the result's label.
        hindsight: also roll out the whole-session parameters
            (:func:`hindsight_parameters`, :attr:`AdaptationResult.hindsight`).

    Returns:
        the :class:`AdaptationResult`.
    """
    x, u, y, seg = _check_pairs(x, u, x_next, segment)
    if x.shape[1] != model.n or u.shape[1] != model.m:
        raise ValueError(
            f"validate_adaptation: data has n={x.shape[1]}, m={u.shape[1]}; the model "
            f"{model.n}, {model.m}"
        )
    adapter = RLSAdapter(model.weights, model.normalizer, model.activation, config)
    fixed: dict[str, NDArray[np.float64]] = {}
    adapted: dict[str, NDArray[np.float64]] = {}
    steps = {_metric_key(T): max(1, round(T / model.dt)) for T in horizons}
    starts = {key: rollout_starts(seg, H, max_starts) for key, H in steps.items()}
    n_starts = {key: int(st.size) for key, st in starts.items()}
    every = np.unique(np.concatenate([np.zeros(0, np.int64), *starts.values()]))
    theta_all, per = adapted_parameters(adapter, x, u, y, every, session)  # one walk
    stats = AdaptationStats(
        *(sum(getattr(s, f) for s in per) for f in AdaptationStats.__dataclass_fields__)
    )
    theta_hind = hindsight_parameters(adapter, x, u, y, session) if hindsight else None
    hind: dict[str, NDArray[np.float64]] = {}
    hidden = tuple(model.weights[:-1])

    def rmse(err: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.sqrt(np.mean(err.reshape(-1, model.n) ** 2, axis=0))

    for key, H in steps.items():
        st = starts[key]
        if st.size == 0:
            fixed[key] = adapted[key] = np.full(model.n, np.nan)
            if hindsight:
                hind[key] = np.full(model.n, np.nan)
            continue
        idx = st[:, None] + np.arange(H)[None, :]
        X0, U, Y = x[st], u[idx], y[idx]
        fixed[key] = rmse(np.asarray(_mlp_rollout(model, X0, U)) - Y)
        thetas = [("adapted", theta_all[np.searchsorted(every, st)])]
        if theta_hind is not None:
            thetas.append(("hindsight", theta_hind[st]))
        for what, theta in thetas:
            W, b, lin = (np.stack(a) for a in zip(*(adapter.split(t) for t in theta), strict=True))
            pred = _adapted_rollout(hidden, model.normalizer, W, b, lin, X0, U, model.activation)
            (adapted if what == "adapted" else hind)[key] = rmse(np.asarray(pred) - Y)
    return AdaptationResult(
        label=label,
        output_names=model.state_names,
        units=model.state_units,
        horizon_steps=steps,
        n_starts=n_starts,
        fixed=fixed,
        adapted=adapted,
        stats=stats,
        config=config,
        hindsight=hind,
    )


def adaptation_table(results: Sequence[AdaptationResult], title: str = "online adaptation"):
    """A rich table: one row per log/session and output, rollout RMSE (units in the output
    column) without and with adaptation at each horizon, the change in percent, and the change
    with the whole-session parameters (hindsight, when computed)."""
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=title)
    keys = list(results[0].fixed) if results else []
    hind = bool(results) and all(r.hindsight for r in results)
    for col in ("session", "output"):
        t.add_column(col)
    for key in keys:
        h = key.removeprefix("rollout_").removesuffix("_rmse")
        for col in ("fixed", "adapted", "change", *(("hindsight",) if hind else ())):
            t.add_column(f"{h} {col}", justify="right")
    t.add_column("fits / skipped / fallbacks", justify="right")
    for r in results:
        for i, name in enumerate(r.output_names):
            unit = escape(f" [{r.units[i]}]") if r.units else ""
            cells = []
            for key in keys:
                f, a, c = r.fixed[key][i], r.adapted[key][i], r.change(key)[i]
                cells += [
                    "n/a" if not math.isfinite(f) else f"{f:.4f}",
                    "n/a" if not math.isfinite(a) else f"{a:.4f}",
                    "n/a" if not math.isfinite(c) else f"{c:+.1f} %",
                ]
                if hind:
                    c = r.hindsight_change(key)[i]
                    cells.append("n/a" if not math.isfinite(c) else f"{c:+.1f} %")
            s = r.stats
            counts = (
                f"{s.updates} / {s.skipped_nonfinite + s.skipped_residual} / {s.fallbacks}"
                if i == 0
                else ""
            )
            t.add_row(r.label if i == 0 else "", name + unit, *cells, counts)
    t.caption = (
        "rollout RMSE of the trained model and of its last layer fitted online (recursive "
        "least squares) on the log's past only; change < 0: adaptation helps; hindsight: "
        "the change with constant parameters fitted on the whole session (sees the future: "
        "the bound of what the adapted parameters can explain)"
    )
    return t


# --------------------------------------------------------------------------------------------
# Ensemble spread
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SpreadTable:
    """Predictive spread of an ensemble beside its error, per output and horizon.

    Attributes:
        output_names: the ``n`` outputs; units: their units (may be empty).
        members: ``K``.
        spread: ``{metric: [n]}``, the RMS over starts and steps of the members' standard
            deviation (``ddof = 0``) about their mean rollout.
        rmse: ``{metric: [n]}``, RMSE of member 0's rollouts (the model the MPC plans on).
        correlation: ``{metric: [n]}``, Spearman rank correlation across rollout starts of
            each start's spread with member 0's error there (both RMS over the steps); > 0:
            the spread is larger where the model is wrong. ``nan`` with fewer than 3 starts
            or a constant spread (identical members).
        n_starts: starts per metric.
    """

    output_names: tuple[str, ...]
    units: tuple[str, ...]
    members: int
    spread: dict[str, NDArray[np.float64]]
    rmse: dict[str, NDArray[np.float64]]
    correlation: dict[str, NDArray[np.float64]]
    n_starts: dict[str, int]

    def to_json(self) -> dict[str, Any]:
        """JSON-ready: ``{members, outputs: {name: {metric: {spread, rmse, correlation}}}}``."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "members": self.members,
            "n_starts": dict(self.n_starts),
            "outputs": {
                name: {
                    m: {
                        "spread": num(self.spread[m][i]),
                        "rmse": num(self.rmse[m][i]),
                        "correlation": num(self.correlation[m][i]),
                    }
                    for m in self.spread
                }
                for i, name in enumerate(self.output_names)
            },
        }

    def rich_table(self, title: str = "ensemble spread"):  # -> rich.table.Table
        """One row per output and horizon: spread, RMSE (units in the output column) and
        their rank correlation across starts."""
        from rich.markup import escape
        from rich.table import Table

        t = Table(title=f"{title} ({self.members} members)")
        for col in ("output", "metric", "starts", "spread", "RMSE (member 0)", "corr."):
            t.add_column(col, justify="left" if col in ("output", "metric") else "right")

        def cell(v: float, fmt: str) -> str:
            return "n/a" if not math.isfinite(v) else format(v, fmt)

        for i, name in enumerate(self.output_names):
            unit = escape(f" [{self.units[i]}]") if self.units else ""
            for m in self.spread:
                t.add_row(
                    name + unit, m, str(self.n_starts[m]), cell(self.spread[m][i], ".4f"),
                    cell(self.rmse[m][i], ".4f"), cell(self.correlation[m][i], "+.2f"),
                )  # fmt: skip
        return t


def ensemble_spread(
    members: Sequence[MLPModel],
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    segment: ArrayLike,
    *,
    horizons: Sequence[float] = (1.0, 3.0),
    max_starts: int | None = 2000,
) -> SpreadTable:
    """The members' rollout spread and member 0's rollout error on the same starts as
    :func:`validate` (one-step: ``horizon`` of one period, key ``one_step_rmse``).

    Args:
        members: the ``K`` ensemble members (same names and dt).
        x: ``[K_rows, n]``; u: ``[K_rows, m]``; x_next: ``[K_rows, n]``; segment: ``[K_rows]``.
        horizons: rollout horizons, s.
        max_starts: at most this many starts per horizon.

    Returns:
        the :class:`SpreadTable`.
    """
    from scipy.stats import spearmanr

    if not members:
        raise ValueError("ensemble_spread: no members")
    x, u, y, seg = _check_pairs(x, u, x_next, segment)
    m0 = members[0]
    for k, mem in enumerate(members):
        if mem.state_names != m0.state_names or not math.isclose(mem.dt, m0.dt):
            raise ValueError(f"ensemble_spread: member {k} has other states or dt than member 0")
    spread: dict[str, NDArray[np.float64]] = {}
    rmse_: dict[str, NDArray[np.float64]] = {}
    corr: dict[str, NDArray[np.float64]] = {}
    n_starts: dict[str, int] = {}
    keys = [("one_step_rmse", 1)] + [(_metric_key(T), max(1, round(T / m0.dt))) for T in horizons]
    for key, H in keys:
        starts = rollout_starts(seg, H, max_starts)
        n_starts[key] = int(starts.size)
        if starts.size == 0:
            spread[key] = rmse_[key] = corr[key] = np.full(m0.n, np.nan)
            continue
        idx = starts[:, None] + np.arange(H)[None, :]
        X0, U, Y = x[starts], u[idx], y[idx]
        P = np.stack([np.asarray(_mlp_rollout(mem, X0, U)) for mem in members])  # [K, S, H, n]
        sd = P.std(axis=0)  # [S, H, n]
        err = P[0] - Y
        spread[key] = np.sqrt(np.mean(sd**2, axis=(0, 1)))
        rmse_[key] = np.sqrt(np.mean(err**2, axis=(0, 1)))
        sd_s = np.sqrt(np.mean(sd**2, axis=1))  # [S, n]
        err_s = np.sqrt(np.mean(err**2, axis=1))
        c = np.full(m0.n, np.nan)
        tiny = 1e-12 * np.maximum(np.max(np.abs(P), axis=(0, 1, 2)), 1e-300)  # rounding only
        for i in range(m0.n):
            if starts.size >= 3 and np.ptp(sd_s[:, i]) > tiny[i] and np.ptp(err_s[:, i]) > 0:
                c[i] = float(spearmanr(sd_s[:, i], err_s[:, i]).statistic)
        corr[key] = c
    return SpreadTable(
        output_names=m0.state_names,
        units=m0.state_units,
        members=len(members),
        spread=spread,
        rmse=rmse_,
        correlation=corr,
        n_starts=n_starts,
    )
