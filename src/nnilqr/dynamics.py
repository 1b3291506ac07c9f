"""Learned vehicle dynamics: the paper's MLP, its training, its Jacobians and its model file.

Contract (all shapes in the docstrings):

- A model maps one state and one command to the next state, ``x_{t+1} = f(x_t, u_t)`` with
  ``x [n]`` and ``u [m]``. :class:`MLPModel` is a frozen dataclass registered as a JAX pytree:
  the weights and the normalizer are leaves, names, ``dt`` and metadata are static, so a model
  can be passed straight into ``jax.jit``/``vmap``/``grad``. :func:`mlp_apply` is the same map
  as a pure function of arrays, for problems that pass the weights through iLQR ``params``.
- Inputs ``(x_t, u_t)`` are whitened with the mean and standard deviation of the *training*
  split only; the network predicts the whitened target (the next state, or with
  ``predict_delta`` the increment ``x_{t+1} - x_t``) and the output is de-normalized.
- :func:`fit` trains with optax (AdamW, minibatches, warmup + cosine learning-rate schedule)
  on the error of ``FitConfig.rollout_steps``-step open-loop rollouts (:func:`rollout_loss` on
  the windows of :func:`rollout_windows`; one step is the paper's loss) and stops early, on
  the same loss, on a validation split made of whole time blocks of contiguous segments,
  never of random rows (:func:`block_split`). It also fits the linear ARX baseline on the same
  training rows and stores it, with the split, in the model's metadata, so a saved model can be
  validated against its baselines on new data without the training data.
- :func:`save` / :func:`load` write one ``.npz`` holding the weights and a JSON ``metadata``
  entry; the round trip is bit-exact.

The modelled states are rates (speeds, yaw rate, steering rate), so no angle wrapping happens
here; a model of an angle state would need it in its loss.

This module is a foundation: it trains on arrays and imports nothing else of ``nnilqr``
(the package version is read lazily when a model is built).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import secrets
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.custom_derivatives import SymbolicZero
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "ACTIVATIONS",
    "FORMAT",
    "ArxModel",
    "FitConfig",
    "MLPModel",
    "MLPStep",
    "ModelFileError",
    "Normalizer",
    "Split",
    "TrainSummary",
    "block_split",
    "fit",
    "fit_arx",
    "fit_ensemble",
    "init_weights",
    "load",
    "load_ensemble",
    "mlp_apply",
    "mlp_jacobian",
    "mlp_step",
    "rollout_loss",
    "rollout_windows",
    "save",
]

FORMAT = "nnilqr-mlp-dynamics/1"
"""Identifier written into every model file; :func:`load` refuses any other."""


def _relu_grad(a: jax.Array) -> jax.Array:
    return (a > 0).astype(a.dtype)


def _tanh_grad(a: jax.Array) -> jax.Array:
    return 1.0 - jnp.tanh(a) ** 2


ACTIVATIONS: dict[str, tuple[Callable[[jax.Array], jax.Array], Callable[[jax.Array], jax.Array]]]
ACTIVATIONS = {
    "relu": (jax.nn.relu, _relu_grad),
    "tanh": (jnp.tanh, _tanh_grad),
    "softplus": (jax.nn.softplus, jax.nn.sigmoid),
}
"""Hidden-layer activations by name: (function, derivative) for the analytic Jacobian."""


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Normalizer:
    """Whitening of the inputs and de-normalization of the outputs (all leaves).

    Attributes:
        in_mean: mean of the training inputs ``[n + m]`` (states first, then commands).
        in_std: their standard deviation ``[n + m]`` (floored, never zero).
        out_mean: mean of the training target ``[n]`` (next state, or increment).
        out_std: its standard deviation ``[n]``.
        delta_mask: ``[n]``, 1 where the network predicts the increment ``x_{t+1} - x_t``,
            0 where it predicts ``x_{t+1}`` itself; keeps :func:`mlp_apply` branch-free.
        linear: ``[n + m, n]`` linear skip term in whitened coordinates, added to the
            network's output (all zeros for the paper's plain MLP). With it the model is
            "affine (ARX-like) part + MLP residual", which represents near-linear channels
            exactly (see ``FitConfig.linear_skip``).
    """

    in_mean: Any
    in_std: Any
    out_mean: Any
    out_std: Any
    delta_mask: Any
    linear: Any


def mlp_apply(
    weights: Sequence[tuple[Any, Any]],
    normalizer: Normalizer,
    x: ArrayLike,
    u: ArrayLike,
    *,
    activation: str = "relu",
) -> jax.Array:
    """Next state of the whitened MLP, as a pure function of arrays.

    Args:
        weights: layers ``((W_0 [n+m, h_0], b_0 [h_0]), ..., (W_L [h_{L-1}, n], b_L [n]))``.
        normalizer: the :class:`Normalizer` (leaves only).
        x: state ``[n]`` or ``[B, n]``.
        u: command ``[m]`` or ``[B, m]``.
        activation: hidden activation name, a key of :data:`ACTIVATIONS` (static).

    Returns:
        next state ``[n]`` or ``[B, n]``.
    """
    act = ACTIVATIONS[activation][0]
    x = jnp.asarray(x)
    u = jnp.asarray(u)
    z = (jnp.concatenate([x, u], axis=-1) - normalizer.in_mean) / normalizer.in_std
    h = z
    for W, b in weights[:-1]:
        h = act(h @ W + b)
    W, b = weights[-1]
    y = (h @ W + b + z @ normalizer.linear) * normalizer.out_std + normalizer.out_mean
    return normalizer.delta_mask * x + y


def _mlp_value_and_jacobian(
    weights: Sequence[tuple[Any, Any]],
    normalizer: Normalizer,
    x: jax.Array,
    u: jax.Array,
    activation: str,
) -> tuple[jax.Array, jax.Array]:
    """:func:`mlp_apply` and its Jacobian ``d x_next / d (x, u)`` ``[n, n+m]`` in one pass."""
    act, dact = ACTIVATIONS[activation]
    n = x.shape[-1]
    z = (jnp.concatenate([x, u]) - normalizer.in_mean) / normalizer.in_std
    h = z
    J = (1.0 / normalizer.in_std)[None, :] * weights[0][0].T  # d a_0 / d (x, u) [h_0, n+m]
    for i, (W, b) in enumerate(weights[:-1]):
        a = h @ W + b
        if i > 0:
            J = W.T @ J
        J = dact(a)[:, None] * J
        h = act(a)
    W, b = weights[-1]
    y = (h @ W + b + z @ normalizer.linear) * normalizer.out_std + normalizer.out_mean
    J = normalizer.out_std[:, None] * (W.T @ J + normalizer.linear.T / normalizer.in_std[None, :])
    J = J.at[:, :n].add(jnp.diag(normalizer.delta_mask))
    return normalizer.delta_mask * x + y, J


def mlp_jacobian(
    weights: Sequence[tuple[Any, Any]],
    normalizer: Normalizer,
    x: ArrayLike,
    u: ArrayLike,
    *,
    activation: str = "relu",
) -> tuple[jax.Array, jax.Array]:
    """Analytic Jacobians of :func:`mlp_apply` at one point, chained through the layers.

    Args:
        weights, normalizer, activation: as for :func:`mlp_apply`.
        x: state ``[n]``.
        u: command ``[m]``.

    Returns:
        ``(A [n, n], B [n, m])`` with ``A = d x_{t+1} / d x_t`` and ``B = d x_{t+1} / d u_t``.
        At a ReLU kink the derivative of the inactive side (0) is taken.
    """
    x = jnp.asarray(x)
    u = jnp.asarray(u)
    _, J = _mlp_value_and_jacobian(weights, normalizer, x, u, activation)
    n = x.shape[-1]
    return J[:, :n], J[:, n:]


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def mlp_step(
    weights: Sequence[tuple[Any, Any]],
    normalizer: Normalizer,
    x: jax.Array,
    u: jax.Array,
    activation: str = "relu",
) -> jax.Array:
    """:func:`mlp_apply` for one point (``x [n]``, ``u [m]`` -> ``[n]``) with an analytic
    forward-mode derivative, for the controller's linearizations.

    ``jax.jacfwd`` of :func:`mlp_apply` pushes every tangent of the caller (13 for the GEM's
    error state and command) through the hidden layers; this rule forms ``d x_next / d (x, u)``
    once per point (``n + m`` columns, 5 for the GEM) and multiplies the tangents by it.
    Tangents of the weights, when a caller has any, are propagated exactly (by the plain
    function's JVP), so the function stays correct for any differentiation. At a ReLU kink
    the inactive side's derivative (0) is taken, as in :func:`mlp_jacobian`.
    """
    return mlp_apply(weights, normalizer, x, u, activation=activation)


def _mlp_step_jvp(activation: str, primals: tuple, tangents: tuple) -> tuple:
    weights, normalizer, x, u = primals
    t_weights, t_norm, t_x, t_u = tangents
    is_zero = lambda t: isinstance(t, SymbolicZero)  # noqa: E731
    x = jnp.asarray(x)
    u = jnp.asarray(u)
    if x.ndim != 1 or u.ndim != 1:  # batched call: the plain function's JVP
        inst = jax.tree_util.tree_map(
            lambda t, p: jnp.zeros_like(p) if is_zero(t) else t,
            tangents,
            primals,
            is_leaf=is_zero,
        )
        return jax.jvp(lambda *a: mlp_apply(*a, activation=activation), primals, inst)
    y, J = _mlp_value_and_jacobian(weights, normalizer, x, u, activation)
    n = x.shape[0]
    t_out = jnp.zeros_like(y)
    if not is_zero(t_x):
        t_out = t_out + J[:, :n] @ t_x
    if not is_zero(t_u):
        t_out = t_out + J[:, n:] @ t_u
    leaves = jax.tree_util.tree_leaves((t_weights, t_norm), is_leaf=is_zero)
    if not all(is_zero(t) for t in leaves):
        inst = jax.tree_util.tree_map(
            lambda t, p: jnp.zeros_like(p) if is_zero(t) else t,
            (t_weights, t_norm),
            (weights, normalizer),
            is_leaf=is_zero,
        )
        _, t_w = jax.jvp(
            lambda w, nrm: mlp_apply(w, nrm, x, u, activation=activation),
            (weights, normalizer),
            inst,
        )
        t_out = t_out + t_w
    return y, t_out


mlp_step.defjvp(_mlp_step_jvp, symbolic_zeros=True)


@dataclass(frozen=True)
class MLPStep:
    """:func:`mlp_step` as a tracking problem's ``model_step(xm [n], u [m], model_params) ->
    xm_next [n]`` with ``model_params = (weights, normalizer)``.

    A named callable rather than a closure so that a compiled backend (``ilqr_numba``) can
    recognise the model as this MLP and read its activation.

    Attributes:
        activation: hidden activation, a key of :data:`ACTIVATIONS`.
    """

    activation: str = "relu"

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"MLPStep: activation {self.activation!r} unknown, use one of {sorted(ACTIVATIONS)}"
            )

    def __call__(self, xm: Any, u: Any, model_params: Any) -> jax.Array:
        """Next model state ``[n]`` from ``xm [n]``, ``u [m]``, ``(weights, normalizer)``."""
        weights, normalizer = model_params
        return mlp_step(weights, normalizer, xm, u, self.activation)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class MLPModel:
    """The learned dynamics ``x_{t+1} = f(x_t, u_t)``: a frozen dataclass pytree.

    Leaves: ``weights`` and ``normalizer``. Static (hashable, part of the jit cache key):
    names, units, ``dt``, ``activation`` and ``metadata_json`` (training summary, provenance,
    ARX baseline, split, package version).

    Attributes:
        weights: ``((W_0, b_0), ..., (W_L, b_L))``, ``W_i [in_i, out_i]``, ``b_i [out_i]``.
        normalizer: input/output whitening, see :class:`Normalizer`.
        state_names: names of the ``n`` states, e.g. ``("v", "w")``.
        control_names: names of the ``m`` commands, e.g. ``("v_cmd", "w_cmd")``.
        dt: sample period of the pairs in seconds.
        state_units: units of the states (same length as ``state_names``).
        control_units: units of the commands.
        activation: hidden activation, a key of :data:`ACTIVATIONS`.
        metadata_json: JSON object with everything else (see :attr:`metadata`).
    """

    weights: tuple[tuple[Any, Any], ...]
    normalizer: Normalizer
    state_names: tuple[str, ...] = field(metadata={"static": True})
    control_names: tuple[str, ...] = field(metadata={"static": True})
    dt: float = field(metadata={"static": True})
    state_units: tuple[str, ...] = field(default=(), metadata={"static": True})
    control_units: tuple[str, ...] = field(default=(), metadata={"static": True})
    activation: str = field(default="relu", metadata={"static": True})
    metadata_json: str = field(default="{}", metadata={"static": True})

    def __post_init__(self) -> None:
        # Under jit/vmap the leaves are tracers or placeholders: check only concrete layouts.
        n, m = len(self.state_names), len(self.control_names)
        if n == 0 or m == 0:
            raise ValueError("MLPModel: state_names and control_names must be non-empty")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"MLPModel: dt must be positive and finite, got {self.dt}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"MLPModel: activation {self.activation!r} unknown, "
                f"use one of {sorted(ACTIVATIONS)}"
            )
        for units, names, what in (
            (self.state_units, self.state_names, "state_units"),
            (self.control_units, self.control_names, "control_units"),
        ):
            if units and len(units) != len(names):
                raise ValueError(
                    f"MLPModel: {what} has {len(units)} entries, expected {len(names)}"
                )
        W0 = self.weights[0][0] if self.weights else None
        WL = self.weights[-1][0] if self.weights else None
        if hasattr(W0, "shape") and hasattr(WL, "shape") and len(W0.shape) == 2:
            if W0.shape[0] != n + m or WL.shape[1] != n:
                raise ValueError(
                    f"MLPModel: layer shapes {W0.shape}...{WL.shape} do not fit n={n} states and "
                    f"m={m} commands"
                )

    @property
    def n(self) -> int:
        """Number of states."""
        return len(self.state_names)

    @property
    def m(self) -> int:
        """Number of commands."""
        return len(self.control_names)

    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer widths."""
        return tuple(int(np.shape(W)[1]) for W, _ in self.weights[:-1])

    @property
    def predict_delta(self) -> bool:
        """True when the network predicts the increment ``x_{t+1} - x_t``."""
        return bool(np.all(np.asarray(self.normalizer.delta_mask) == 1.0))

    @property
    def metadata(self) -> dict[str, Any]:
        """The metadata as a dict (a fresh copy each call)."""
        return json.loads(self.metadata_json)

    @property
    def arx(self) -> ArxModel | None:
        """The ARX baseline fitted on the same training rows, when the model carries one."""
        d = self.metadata.get("arx")
        return None if d is None else ArxModel.from_dict(d)

    def predict(self, x: ArrayLike, u: ArrayLike) -> jax.Array:
        """Next state: ``x [n], u [m] -> [n]`` or batched ``x [B, n], u [B, m] -> [B, n]``."""
        return mlp_apply(self.weights, self.normalizer, x, u, activation=self.activation)

    def __call__(self, x: ArrayLike, u: ArrayLike) -> jax.Array:
        """Same as :meth:`predict`."""
        return self.predict(x, u)

    def jacobian(self, x: ArrayLike, u: ArrayLike) -> tuple[jax.Array, jax.Array]:
        """Jacobians ``(A [n, n], B [n, m])`` at ``x [n], u [m]``; batched ``[B, n], [B, m]``
        gives ``(A [B, n, n], B [B, n, m])``. Analytic, usable inside jit."""
        x = jnp.asarray(x)
        u = jnp.asarray(u)
        fn = lambda xx, uu: mlp_jacobian(  # noqa: E731
            self.weights, self.normalizer, xx, uu, activation=self.activation
        )
        if x.ndim == 2:
            return jax.vmap(fn)(x, u)
        return fn(x, u)

    def replace_metadata(self, **entries: Any) -> MLPModel:
        """A copy with ``entries`` merged into the metadata (values must be JSON-serializable)."""
        meta = self.metadata
        meta.update(entries)
        return MLPModel(
            self.weights,
            self.normalizer,
            self.state_names,
            self.control_names,
            self.dt,
            self.state_units,
            self.control_units,
            self.activation,
            json.dumps(meta, sort_keys=True),
        )


def init_weights(
    key: jax.Array, sizes: Sequence[int], dtype: Any = jnp.float64
) -> tuple[tuple[jax.Array, jax.Array], ...]:
    """He-uniform weights and zero biases for layer sizes ``(d_in, h_0, ..., d_out)``.

    The last layer is scaled by 0.1 so that an untrained increment model starts near identity.
    """
    layers = []
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:], strict=True)):
        lim = math.sqrt(6.0 / a) * (0.1 if i == len(sizes) - 2 else 1.0)
        layers.append(
            (jax.random.uniform(k, (a, b), dtype, -lim, lim), jnp.zeros((b,), dtype=dtype))
        )
    return tuple(layers)


# --------------------------------------------------------------------------------------------
# Linear ARX model (the baseline the MLP must beat; stored in the model file)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ArxModel:
    """Affine one-step model ``x_{t+1} = A x_t + B u_t + c`` (least squares on the same pairs).

    Attributes:
        A: ``[n, n]``; B: ``[n, m]``; c: ``[n]`` (numpy float64).
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    c: NDArray[np.float64]

    def __post_init__(self) -> None:
        A, B, c = (np.asarray(a, dtype=np.float64) for a in (self.A, self.B, self.c))
        n = c.shape[0] if c.ndim == 1 else -1
        if c.ndim != 1 or A.shape != (n, n) or B.ndim != 2 or B.shape[0] != n:
            raise ValueError(f"ArxModel: inconsistent shapes A {A.shape}, B {B.shape}, c {c.shape}")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "c", c)

    def predict(self, x: ArrayLike, u: ArrayLike) -> jax.Array:
        """Next state: ``x [n], u [m] -> [n]`` or batched ``[B, n], [B, m] -> [B, n]``."""
        return jnp.asarray(x) @ self.A.T + jnp.asarray(u) @ self.B.T + self.c

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (floats are written with full precision by ``json``)."""
        return {"A": self.A.tolist(), "B": self.B.tolist(), "c": self.c.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ArxModel:
        """Inverse of :meth:`to_dict`."""
        return cls(np.asarray(d["A"]), np.asarray(d["B"]), np.asarray(d["c"]))


def fit_arx(x: ArrayLike, u: ArrayLike, x_next: ArrayLike) -> ArxModel:
    """Least-squares ARX fit (``numpy.linalg.lstsq``) of ``x_next ≈ A x + B u + c``.

    Args:
        x: states ``[K, n]``; u: commands ``[K, m]``; x_next: next states ``[K, n]``.

    Returns:
        the fitted :class:`ArxModel`.
    """
    x, u, y = _check_pairs(x, u, x_next)
    K, n = x.shape
    if K < x.shape[1] + u.shape[1] + 1:
        raise ValueError(f"fit_arx: {K} pairs are too few for {n + u.shape[1] + 1} coefficients")
    Phi = np.concatenate([x, u, np.ones((K, 1))], axis=1)
    theta, *_ = np.linalg.lstsq(Phi, y, rcond=None)
    return ArxModel(theta[:n].T, theta[n:-1].T, theta[-1])


# --------------------------------------------------------------------------------------------
# Training configuration, split and summary
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitConfig:
    """Training settings. Defaults are those used for the TAMU Warthog and GEM logs.

    Attributes:
        hidden: hidden layer widths (paper: two layers of 64).
        activation: hidden activation, a key of :data:`ACTIVATIONS` (paper: ReLU).
        predict_delta: predict the increment ``x_{t+1} - x_t`` instead of ``x_{t+1}``
            (better on the held-out TAMU Warthog rollouts, see benchmarks/bench_train.py).
        linear_skip: add a trained linear term from the whitened inputs to the output,
            initialized at the least-squares (ARX) solution: "affine part + MLP residual".
            False is the paper's plain MLP.
        epochs: maximum number of passes over the training rows.
        batch_size: minibatch size (capped at the number of training rows).
        lr: peak learning rate of the warmup + cosine schedule.
        lr_final_fraction: final learning rate as a fraction of ``lr``.
        warmup_epochs: linear warmup length in epochs.
        weight_decay: AdamW decoupled weight decay (0 disables it).
        patience: epochs without a validation improvement before stopping.
        min_delta: relative validation improvement that counts as one.
        val_fraction: fraction of the rows held out for early stopping, in whole blocks.
        block_seconds: length of the time blocks of the early-stopping split. Default 5 s:
            many short blocks sample the same driving as the fitted rows. With 20 s blocks,
            the TAMU Warthog log's training part gave only ~8 validation blocks, and its only
            fast-reverse run (about 6 s at -3 m/s, outside the fitted rows' range) fell into one
            of them for seed 0. The validation loss then rose from epoch 1 (the ReLU residual
            extrapolates there), so training stopped at the ARX start, although the held-out
            1 s / 3 s rollouts kept improving.
        rollout_steps: ``H``, the training loss is the error of open-loop rollouts (the model
            fed its own predictions from the measured first state, driven by the logged
            commands) on windows of up to ``H`` consecutive rows of one segment and one
            early-stopping block (:func:`rollout_windows`, never across a segment or session
            boundary); 1 is the paper's one-step loss. A segment shorter than ``H`` (or its
            tail) gives a shorter window, so every pair is used (the Warthog TAMU log's exact
            pairs come in runs of median 3); ``H`` longer than every segment is refused. The
            loss is the mean over the real steps of all windows and the outputs of the squared
            error in units of the spread of the one-step target (:func:`rollout_loss`); early
            stopping measures the same loss on the validation blocks' windows. Default 10
            (0.5 s at 20 Hz): on the held-out TAMU Warthog blocks it lowered the 1 s / 3 s
            rollout RMSE of the one-step-trained MLP by about a third and made it beat the ARX
            baseline (benchmarks/bench_train.py); leave-one-session-out on the Warthog streams
            and the GEM log it scored best, by a rule fixed in advance, against H = 1 and
            H = 1 s (README).
        rollout_stride: with ``H > 1``, a window starts every ``rollout_stride`` rows of a
            segment (capped at ``H``, so no row is left out).
        seed: seed of initialization, split and minibatch order; same seed, same model.
    """

    hidden: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    predict_delta: bool = True
    linear_skip: bool = True
    epochs: int = 100
    batch_size: int = 256
    lr: float = 3e-3
    lr_final_fraction: float = 0.02
    warmup_epochs: int = 5
    weight_decay: float = 1e-5
    patience: int = 20
    min_delta: float = 1e-4
    val_fraction: float = 0.2
    block_seconds: float = 5.0
    rollout_steps: int = 10
    rollout_stride: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        hidden = tuple(self.hidden)
        object.__setattr__(self, "hidden", hidden)
        if not hidden or any((not isinstance(h, int | np.integer)) or h < 1 for h in hidden):
            raise ValueError(f"FitConfig.hidden must be positive integers, got {self.hidden}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"FitConfig.activation {self.activation!r} unknown, "
                f"use one of {sorted(ACTIVATIONS)}"
            )
        for name in ("epochs", "batch_size", "patience", "rollout_steps", "rollout_stride"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                raise ValueError(f"FitConfig.{name} must be a positive integer, got {v!r}")
        if not isinstance(self.warmup_epochs, int | np.integer) or self.warmup_epochs < 0:
            raise ValueError(f"FitConfig.warmup_epochs must be >= 0, got {self.warmup_epochs!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"FitConfig.lr must be positive, got {self.lr}")
        if not (0 < self.lr_final_fraction <= 1):
            raise ValueError(
                f"FitConfig.lr_final_fraction must lie in (0, 1], got {self.lr_final_fraction}"
            )
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"FitConfig.weight_decay must be >= 0, got {self.weight_decay}")
        if not (math.isfinite(self.min_delta) and self.min_delta >= 0):
            raise ValueError(f"FitConfig.min_delta must be >= 0, got {self.min_delta}")
        if not (0 < self.val_fraction < 1):
            raise ValueError(f"FitConfig.val_fraction must lie in (0, 1), got {self.val_fraction}")
        if not (math.isfinite(self.block_seconds) and self.block_seconds > 0):
            raise ValueError(f"FitConfig.block_seconds must be positive, got {self.block_seconds}")
        if not isinstance(self.seed, int | np.integer):
            raise ValueError(f"FitConfig.seed must be an integer, got {self.seed!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Split:
    """A split of the rows into training and validation by whole time blocks.

    Attributes:
        block: block id of every row ``[K]``; a block is a run of consecutive rows of one
            segment at most ``block_seconds`` long, so block ids are also valid segment ids
            for rollouts on either side of the split.
        val: ``[K]`` bool, True for the validation rows.
        blocks: ``(segment, first_row, end_row, is_val)`` per block (``end_row`` exclusive).
    """

    block: NDArray[np.int64]
    val: NDArray[np.bool_]
    blocks: tuple[tuple[int, int, int, bool], ...]

    @property
    def train(self) -> NDArray[np.bool_]:
        """``[K]`` bool, True for the training rows."""
        return ~self.val

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready definition (enough to rebuild the masks for the same rows)."""
        return {"blocks": [list(b) for b in self.blocks], "rows": int(self.block.shape[0])}


def _segment_runs(segment: NDArray[np.int64]) -> list[tuple[int, int, int]]:
    """Runs of equal consecutive segment ids: ``(segment, start, end)``."""
    K = segment.shape[0]
    cuts = np.flatnonzero(np.diff(segment) != 0) + 1
    starts = np.concatenate([[0], cuts])
    ends = np.concatenate([cuts, [K]])
    return [(int(segment[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def block_split(
    segment: ArrayLike,
    dt: float,
    *,
    val_fraction: float,
    block_seconds: float,
    seed: int,
    t: ArrayLike | None = None,
) -> Split:
    """Split rows into training and validation by whole contiguous time blocks.

    Without ``t``, every run of one segment is cut into blocks of ``round(block_seconds / dt)``
    rows (the last block of a run takes the remainder when that is under half a block). With
    the time stamps ``t``, blocks are windows of ``block_seconds`` of the time axis: a block
    ends when the window is full or time goes backwards (a new file), but not at a short
    segment break, so logs full of small gaps still split into long blocks. Whole blocks,
    drawn in a seeded random order, go to validation until ``val_fraction`` of the rows is
    reached; no single row is ever drawn on its own. At least one block stays on each side.

    Args:
        segment: segment id of every row ``[K]`` (rows in time order).
        dt: sample period in seconds.
        val_fraction: target validation fraction in (0, 1).
        block_seconds: block length in seconds.
        seed: seed of the block draw.
        t: optional time stamps ``[K]`` in seconds (see above).

    Returns:
        the :class:`Split`.
    """
    seg = np.asarray(segment)
    if seg.ndim != 1 or seg.shape[0] == 0:
        raise ValueError(f"block_split: segment must be a non-empty [K] array, got {seg.shape}")
    if not (0 < val_fraction < 1):
        raise ValueError(f"block_split: val_fraction must lie in (0, 1), got {val_fraction}")
    if not (dt > 0 and block_seconds > 0):
        raise ValueError(
            f"block_split: dt and block_seconds must be positive ({dt}, {block_seconds})"
        )
    L = max(1, round(block_seconds / dt))
    blocks: list[tuple[int, int, int]] = []
    if t is not None:
        tt = np.asarray(t, dtype=np.float64)
        if tt.shape != seg.shape or not np.isfinite(tt).all():
            raise ValueError(f"block_split: t must be a finite [K] = {seg.shape} array")
        b0 = 0
        for k in range(1, seg.shape[0] + 1):
            if k == seg.shape[0] or tt[k] < tt[k - 1] or tt[k] - tt[b0] >= block_seconds:
                blocks.append((int(seg[b0]), b0, k))
                b0 = k
    else:
        for s, a, e in _segment_runs(seg.astype(np.int64)):
            starts = list(range(a, e, L))
            if len(starts) > 1 and e - starts[-1] < L / 2:
                starts.pop()
            ends = [*starts[1:], e]
            blocks.extend((s, b0, b1) for b0, b1 in zip(starts, ends, strict=True))
    if len(blocks) < 2:
        raise ValueError(
            f"block_split: {seg.shape[0]} rows give only {len(blocks)} block of {L} rows; "
            "lower block_seconds or provide more data"
        )
    K = seg.shape[0]
    order = np.random.default_rng(seed).permutation(len(blocks))
    is_val = np.zeros(len(blocks), dtype=bool)
    n_val = 0
    for i in order[:-1]:
        if n_val >= val_fraction * K:
            break
        size = blocks[i][2] - blocks[i][1]
        # take the block unless it overshoots the target by more than it helps
        if n_val + size - val_fraction * K > val_fraction * K - n_val and n_val > 0:
            continue
        is_val[i] = True
        n_val += size
    if not is_val.any():
        is_val[order[0]] = True
    block = np.empty(K, dtype=np.int64)
    val = np.zeros(K, dtype=bool)
    for i, (_, b0, b1) in enumerate(blocks):
        block[b0:b1] = i
        val[b0:b1] = is_val[i]
    return Split(
        block,
        val,
        tuple((s, b0, b1, bool(v)) for (s, b0, b1), v in zip(blocks, is_val, strict=True)),
    )


@dataclass(frozen=True)
class TrainSummary:
    """What happened during :func:`fit`.

    Attributes:
        epochs_run: epochs actually run.
        best_epoch: epoch (1-based) of the kept weights (lowest validation loss).
        best_val_loss: validation loss at ``best_epoch``: :func:`rollout_loss` on the
            windows of the validation blocks (with ``rollout_steps = 1`` the MSE of the
            whitened target).
        stopped_early: True when patience ran out before ``config.epochs``.
        n_train: training rows; n_val: validation rows.
        train_loss: mean training loss per epoch ``[epochs_run]``.
        val_loss: validation loss per epoch ``[epochs_run]``.
        wall_time_s: training wall time (including compilation).
        compile_time_s: time of the first (compiling) epoch call.
        samples_per_s: training rows processed per second after compilation.
        config: the :class:`FitConfig` used.
        split: the :class:`Split` used.
    """

    epochs_run: int
    best_epoch: int
    best_val_loss: float
    stopped_early: bool
    n_train: int
    n_val: int
    train_loss: tuple[float, ...]
    val_loss: tuple[float, ...]
    wall_time_s: float
    compile_time_s: float
    samples_per_s: float
    config: FitConfig
    split: Split

    def to_dict(self, *, history: bool = True) -> dict[str, Any]:
        """JSON-ready form (split as its definition)."""
        d = {
            "epochs_run": self.epochs_run,
            "best_epoch": self.best_epoch,
            "best_val_loss": self.best_val_loss,
            "stopped_early": self.stopped_early,
            "n_train": self.n_train,
            "n_val": self.n_val,
            "wall_time_s": self.wall_time_s,
            "compile_time_s": self.compile_time_s,
            "samples_per_s": self.samples_per_s,
            "config": self.config.to_dict(),
        }
        if history:
            d["train_loss"] = list(self.train_loss)
            d["val_loss"] = list(self.val_loss)
        return d


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def _check_pairs(
    x: ArrayLike, u: ArrayLike, x_next: ArrayLike, segment: ArrayLike | None = None
) -> tuple[NDArray[np.float64], ...]:
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    y = np.asarray(x_next, dtype=np.float64)
    if x.ndim != 2 or u.ndim != 2 or y.shape != x.shape or u.shape[0] != x.shape[0]:
        raise ValueError(
            f"expected x [K, n], u [K, m], x_next [K, n]; got {x.shape}, {u.shape}, {y.shape}"
        )
    for name, a in (("x", x), ("u", u), ("x_next", y)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(
                f"{name} has {int(bad.sum())} non-finite rows of {a.shape[0]} "
                f"(first at row {int(np.flatnonzero(bad)[0])}); clean the log first"
            )
    out = (x, u, y)
    if segment is not None:
        seg = np.asarray(segment)
        if seg.shape != (x.shape[0],):
            raise ValueError(f"segment must be [K] = [{x.shape[0]}], got {seg.shape}")
        if not np.issubdtype(seg.dtype, np.integer):
            raise ValueError(f"segment must hold integer ids, got dtype {seg.dtype}")
        out = (*out, seg.astype(np.int64))
    return out


def _windows(
    run_key: NDArray[np.int64], H: int, stride: int
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Rollout windows of at most ``H`` consecutive rows of one run, covering every row.

    A window starts every ``stride`` rows of a run (counted from the run's first row) and
    holds ``min(H, rows left in the run)`` steps, so a run shorter than ``H`` (a log cut into
    many short segments) still contributes its pairs as a shorter rollout instead of being
    dropped. Windows are padded to ``H`` by repeating their last row, with ``mask`` False on
    the padding.

    Args:
        run_key: run id of every row ``[K]`` (a run is a stretch of equal consecutive ids).
        H: window length (>= 1).
        stride: rows between window starts inside a run (>= 1).

    Returns:
        ``(rows [W, H], mask [W, H])``: row indices and which of them are real steps.
    """
    K = run_key.shape[0]
    if K == 0:
        return np.zeros((0, H), np.int64), np.zeros((0, H), bool)
    first = np.r_[0, np.flatnonzero(np.diff(run_key) != 0) + 1]  # first row of each run
    end = np.r_[first[1:], K]  # one past the last row of each run
    run = np.searchsorted(first, np.arange(K), side="right") - 1
    k = np.flatnonzero((np.arange(K) - first[run]) % stride == 0)
    last = end[run[k]] - 1  # last row of each start's run
    rows = k[:, None] + np.arange(H)[None, :]
    mask = rows <= last[:, None]
    return np.minimum(rows, last[:, None]).astype(np.int64), mask


def rollout_windows(
    segment: ArrayLike,
    block: ArrayLike | None,
    H: int,
    stride: int,
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """The training windows of the multi-step loss: up to ``H`` consecutive rows of one run
    of equal ``(segment, block)`` ids, a window starting every ``min(stride, H)`` rows of a
    run, so no window crosses a segment (or session) boundary or an early-stopping block and
    every row is the first real step of some window when ``stride = 1`` (a real step of some
    window for any stride). A run shorter than ``H`` (or its tail) gives a shorter window;
    windows are padded to ``H`` by repeating their last row (``mask`` False there). ``H``
    longer than the blocks but not than every segment is accepted: the windows end with
    their block.

    Args:
        segment: segment id of every row ``[K]`` (int; a segment is a stretch of equal
            consecutive ids whose pairs chain: ``x_next`` of one row is ``x`` of the next).
        block: early-stopping block id of every row ``[K]`` (see :class:`Split`), or None.
        H: window length, ``FitConfig.rollout_steps`` (>= 1).
        stride: rows between window starts, ``FitConfig.rollout_stride`` (>= 1).

    Returns:
        ``(rows [W, H], mask [W, H])``: row indices and which of them are real steps.

    Raises:
        ValueError: ``H`` or ``stride`` below 1, or ``H`` longer than every run (no window could
            hold ``H`` steps): the message names ``rollout_steps`` and the segment lengths.
    """
    seg = np.asarray(segment)
    if seg.ndim != 1 or seg.shape[0] == 0:
        raise ValueError(f"rollout_windows: segment must be a non-empty [K] array, got {seg.shape}")
    for name, v in (("rollout_steps", H), ("rollout_stride", stride)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ValueError(f"FitConfig.{name} must be a positive integer, got {v!r}")
    change = np.diff(seg) != 0
    if block is not None:
        blk = np.asarray(block)
        if blk.shape != seg.shape:
            raise ValueError(f"rollout_windows: block {blk.shape} must be [K] = {seg.shape}")
        change = change | (np.diff(blk) != 0)
    seg_len = np.diff(np.r_[0, np.flatnonzero(np.diff(seg) != 0) + 1, seg.shape[0]])
    if H > seg_len.max():
        longest = np.sort(seg_len)[::-1]
        shown = ", ".join(str(int(v)) for v in longest[:8])
        more = f", ... ({longest.size} segments)" if longest.size > 8 else ""
        raise ValueError(
            f"FitConfig.rollout_steps = {H} is longer than every segment of consecutive pairs "
            f"(segment lengths in rows, longest first: {shown}{more}); lower rollout_steps to "
            f"at most {int(longest[0])}"
        )
    run_key = np.concatenate([[0], np.cumsum(change)]).astype(np.int64)
    return _windows(run_key, H, min(stride, H))


def rollout_loss(
    weights: Sequence[tuple[Any, Any]],
    normalizer: Normalizer,
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    rows: ArrayLike,
    mask: ArrayLike,
    *,
    activation: str = "relu",
) -> jax.Array:
    """The training loss of :func:`fit`: open-loop rollouts on windows of consecutive rows.

    Each window ``rows[w] = (r_0, ..., r_{H-1})`` is rolled out from its measured first state
    under the logged commands, ``xhat_0 = x[r_0]``, ``xhat_{k+1} = f(xhat_k, u[r_k])``
    (``jax.lax.scan``), and compared with the measured ``x_next[r_k]``::

        loss = sum_{w,k} mask[w,k] * sum_i ((xhat_{k+1} - x_next[r_k])_i / out_std_i)^2
               / (n * sum_{w,k} mask[w,k])

    the mean over the real steps of all windows and the ``n`` outputs of the squared error in
    units of ``normalizer.out_std`` (the spread of the one-step target). With ``H = 1`` it is
    the paper's one-step loss, the mean squared error of the whitened target (the increment
    ``x_{t+1} - x_t``, or ``x_{t+1}``, minus its mean, over its standard deviation).

    Args:
        weights, normalizer, activation: the model, as for :func:`mlp_apply`.
        x: states ``[K, n]``; u: commands ``[K, m]``; x_next: next states ``[K, n]``.
        rows: windows ``[W, H]`` of row indices (from :func:`rollout_windows`).
        mask: ``[W, H]``, 1 on the real steps, 0 on the padding.

    Returns:
        the scalar loss.
    """
    xj, uj, yj = jnp.asarray(x), jnp.asarray(u), jnp.asarray(x_next)
    rows = jnp.asarray(rows)
    mask = jnp.asarray(mask, dtype=xj.dtype)
    n = xj.shape[1]

    def roll(r):
        def step(xx, k):
            xn = mlp_apply(weights, normalizer, xx, uj[k], activation=activation)
            return xn, xn

        return jax.lax.scan(step, xj[r[0]], r)[1]

    pred = jax.vmap(roll)(rows)
    err2 = jnp.sum(((pred - yj[rows]) / normalizer.out_std) ** 2, axis=-1)  # [W, H]
    return jnp.sum(mask * err2) / (n * jnp.maximum(jnp.sum(mask), 1.0))


def _make_normalizer(
    x: NDArray[np.float64], u: NDArray[np.float64], y: NDArray[np.float64], predict_delta: bool
) -> Normalizer:
    xu = np.concatenate([x, u], axis=1)
    target = y - x if predict_delta else y

    def std(a: NDArray[np.float64]) -> NDArray[np.float64]:
        s = a.std(axis=0)
        return np.where(s > 1e-8 * np.maximum(1.0, np.abs(a).max(axis=0)), s, 1.0)

    n = x.shape[1]
    return Normalizer(
        jnp.asarray(xu.mean(axis=0)),
        jnp.asarray(std(xu)),
        jnp.asarray(target.mean(axis=0)),
        jnp.asarray(std(target)),
        jnp.full((n,), 1.0 if predict_delta else 0.0),
        jnp.zeros((xu.shape[1], n)),
    )


def _progress(enabled: bool):  # -> rich Progress or a no-op stand-in
    if not enabled:
        return None
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    return Progress(
        TextColumn("[bold]training MLP"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("train {task.fields[train]:.3e}  val {task.fields[val]:.3e}"),
        TimeElapsedColumn(),
        transient=False,
    )


def fit(
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    segment: ArrayLike,
    *,
    state_names: Sequence[str],
    control_names: Sequence[str],
    dt: float,
    state_units: Sequence[str] = (),
    control_units: Sequence[str] = (),
    t: ArrayLike | None = None,
    config: FitConfig = FitConfig(),
    provenance: dict[str, Any] | None = None,
    progress: bool = True,
) -> tuple[MLPModel, TrainSummary]:
    """Fit the MLP dynamics (and the ARX baseline) to one-step pairs.

    Args:
        x: states ``[K, n]`` (rows in time order).
        u: commands ``[K, m]``.
        x_next: states one sample later ``[K, n]``; pairs never span a segment break.
        segment: segment id of every row ``[K]`` (int).
        state_names: ``n`` state names; control_names: ``m`` command names.
        dt: sample period in seconds.
        state_units, control_units: optional units, stored in the model.
        t: optional time stamps ``[K]`` (s); the validation blocks then follow the time axis
            across short segment breaks (see :func:`block_split`).
        config: the :class:`FitConfig`.
        provenance: JSON-serializable description of the data (files, cleaning report).
        progress: show a rich progress bar.

    Returns:
        ``(model, summary)``: the model holds the weights of the best validation epoch and,
        in its metadata, the ARX baseline fitted on the same training rows, the split, the
        summary, the provenance and the package version.
    """
    x, u, y, seg = _check_pairs(x, u, x_next, segment)
    n = x.shape[1]
    m = u.shape[1]
    if len(state_names) != n or len(control_names) != m:
        raise ValueError(
            f"fit: {len(state_names)} state names for n={n} and {len(control_names)} control "
            f"names for m={m}"
        )
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"fit: dt must be positive, got {dt}")
    cfg = config
    split = block_split(
        seg,
        dt,
        val_fraction=cfg.val_fraction,
        block_seconds=cfg.block_seconds,
        seed=cfg.seed,
        t=t,
    )
    tr, va = split.train, split.val
    n_train, n_val = int(tr.sum()), int(va.sum())
    if n_train < 2 * (n + m + 1):
        raise ValueError(f"fit: only {n_train} training rows after the split; need more data")

    norm = _make_normalizer(x[tr], u[tr], y[tr], cfg.predict_delta)
    arx = fit_arx(x[tr], u[tr], y[tr])
    activation = cfg.activation

    H = cfg.rollout_steps
    rows_all, mask_all = rollout_windows(seg, split.block, H, cfg.rollout_stride)
    in_tr, in_va = tr[rows_all[:, 0]], va[rows_all[:, 0]]
    if in_tr.sum() < 2 or in_va.sum() < 1:
        raise ValueError(
            f"fit: only {int(in_tr.sum())} training and {int(in_va.sum())} validation windows; "
            "lower FitConfig.block_seconds or provide more data"
        )
    xj, uj, yj = jnp.asarray(x), jnp.asarray(u), jnp.asarray(y)
    Wtr, Mtr = jnp.asarray(rows_all[in_tr]), jnp.asarray(mask_all[in_tr], dtype=xj.dtype)
    Wva, Mva = jnp.asarray(rows_all[in_va]), jnp.asarray(mask_all[in_va], dtype=xj.dtype)

    def loss(params, rows, mask):
        """:func:`rollout_loss` of the weights ``(layers, linear)`` on windows ``rows [b, H]``."""
        w, lin = params
        nm = dataclasses.replace(norm, linear=lin)
        return rollout_loss(w, nm, xj, uj, yj, rows, mask, activation=activation)

    n_win = int(Wtr.shape[0])
    steps_per_window = float(np.mean(mask_all[in_tr].sum(axis=1)))
    bs = min(cfg.batch_size, n_win)
    steps_per_epoch = n_win // bs
    total = cfg.epochs * steps_per_epoch
    warm = min(cfg.warmup_epochs * steps_per_epoch, max(total - 1, 0))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=cfg.lr * 0.1 if warm else cfg.lr,
        peak_value=cfg.lr,
        warmup_steps=warm,
        decay_steps=max(total, warm + 1),
        end_value=cfg.lr * cfg.lr_final_fraction,
    )
    opt = optax.adamw(schedule, weight_decay=cfg.weight_decay)

    key = jax.random.PRNGKey(cfg.seed)
    key, kinit = jax.random.split(key)
    lin0 = jnp.zeros((n + m, n))
    if cfg.linear_skip:  # start from the least-squares affine fit (whitened ARX)
        Z = (np.concatenate([x[tr], u[tr]], 1) - np.asarray(norm.in_mean)) / np.asarray(norm.in_std)
        T = ((y[tr] - x[tr]) if cfg.predict_delta else y[tr]) - np.asarray(norm.out_mean)
        T = T / np.asarray(norm.out_std)
        lin0 = jnp.asarray(np.linalg.lstsq(Z, T, rcond=None)[0])
    layers = init_weights(kinit, (n + m, *cfg.hidden, n))
    if cfg.linear_skip:
        # zero output layer: training starts exactly at the affine (ARX) fit
        layers = (*layers[:-1], tuple(jnp.zeros_like(a) for a in layers[-1]))
    w = (layers, lin0)
    state = opt.init(w)

    @jax.jit
    def epoch(w, state, key):
        perm = jax.random.permutation(key, n_win)[: steps_per_epoch * bs]
        batches = (
            Wtr[perm].reshape(steps_per_epoch, bs, H),
            Mtr[perm].reshape(steps_per_epoch, bs, H),
        )

        def step(carry, batch):
            w, state = carry
            lval, g = jax.value_and_grad(loss)(w, *batch)
            if not cfg.linear_skip:  # the plain MLP keeps a zero linear term
                g = (g[0], jnp.zeros_like(g[1]))
            upd, state = opt.update(g, state, w)
            return (optax.apply_updates(w, upd), state), lval

        (w, state), losses = jax.lax.scan(step, (w, state), batches)
        return w, state, jnp.mean(losses), loss(w, Wva, Mva)

    best_w, best_val, best_epoch = w, math.inf, 0
    train_hist: list[float] = []
    val_hist: list[float] = []
    bar = _progress(progress)
    t0 = time.perf_counter()
    compile_time = 0.0
    stopped = False
    task = None
    if bar is not None:
        bar.start()
        task = bar.add_task("fit", total=cfg.epochs, train=math.nan, val=math.nan)
    try:
        for ep in range(1, cfg.epochs + 1):
            key, k = jax.random.split(key)
            te = time.perf_counter()
            w, state, tl, vl = epoch(w, state, k)
            tl, vl = float(tl), float(vl)
            if ep == 1:
                compile_time = time.perf_counter() - te
            if not (math.isfinite(tl) and math.isfinite(vl)):
                raise FloatingPointError(
                    f"fit: loss became non-finite at epoch {ep} (train {tl}, val {vl}); "
                    f"lower FitConfig.lr (now {cfg.lr})"
                )
            train_hist.append(tl)
            val_hist.append(vl)
            if vl < best_val * (1.0 - cfg.min_delta):
                best_w, best_val, best_epoch = w, vl, ep
            if bar is not None:
                bar.update(task, advance=1, train=tl, val=vl)
            if ep - best_epoch >= cfg.patience:
                stopped = True
                break
    finally:
        if bar is not None:
            bar.stop()
    wall = time.perf_counter() - t0
    ran = len(train_hist)
    steady = wall - compile_time
    sps = (
        (ran - 1) * steps_per_epoch * bs * steps_per_window / steady
        if ran > 1 and steady > 0
        else math.nan
    )

    summary = TrainSummary(
        epochs_run=ran,
        best_epoch=best_epoch,
        best_val_loss=best_val,
        stopped_early=stopped,
        n_train=n_train,
        n_val=n_val,
        train_loss=tuple(train_hist),
        val_loss=tuple(val_hist),
        wall_time_s=wall,
        compile_time_s=compile_time,
        samples_per_s=sps,
        config=cfg,
        split=split,
    )
    from nnilqr import __version__  # lazy: keeps this foundation free of package imports

    meta = {
        "format": FORMAT,
        "version": __version__,
        "architecture": {
            "hidden": list(cfg.hidden),
            "activation": activation,
            "predict_delta": cfg.predict_delta,
            "linear_skip": cfg.linear_skip,
            "rollout_steps": cfg.rollout_steps,
            "inputs": [*state_names, *control_names],
            "outputs": list(state_names),
        },
        "training": summary.to_dict(history=False),
        "split": split.to_dict(),
        "arx": arx.to_dict(),
        "provenance": provenance or {},
    }
    model = MLPModel(
        weights=tuple((jnp.asarray(W), jnp.asarray(b)) for W, b in best_w[0]),
        normalizer=dataclasses.replace(norm, linear=jnp.asarray(best_w[1])),
        state_names=tuple(state_names),
        control_names=tuple(control_names),
        dt=float(dt),
        state_units=tuple(state_units),
        control_units=tuple(control_units),
        activation=activation,
        metadata_json=json.dumps(meta, sort_keys=True, default=_json_default),
    )
    return model, summary


def fit_ensemble(
    x: ArrayLike,
    u: ArrayLike,
    x_next: ArrayLike,
    segment: ArrayLike,
    *,
    members: int,
    config: FitConfig = FitConfig(),
    progress: bool = True,
    **kwargs: Any,
) -> tuple[tuple[MLPModel, ...], tuple[TrainSummary, ...]]:
    """Fit ``members`` MLPs that differ only in their seed: member ``k`` is :func:`fit` with
    ``config.seed + k`` (its own initialization, minibatch order and early-stopping blocks),
    so member 0 is exactly the single model :func:`fit` gives with ``config`` (``members =
    1`` is the paper's model). Their disagreement is the ensemble's predictive spread.

    Args:
        x, u, x_next, segment: the pairs, as for :func:`fit`.
        members: ``K >= 1``.
        config: the training settings of member 0.
        progress: a progress bar per member.
        **kwargs: passed to :func:`fit` (names, dt, units, t, provenance).

    Returns:
        ``(models [K], summaries [K])``; every member's metadata records ``ensemble``
        ``{"members": K, "member": k, "seed": seed}``.
    """
    if isinstance(members, bool) or not isinstance(members, int | np.integer) or members < 1:
        raise ValueError(f"fit_ensemble: members must be an integer >= 1, got {members!r}")
    models, summaries = [], []
    for k in range(int(members)):
        cfg = dataclasses.replace(config, seed=config.seed + k)
        model, summary = fit(x, u, x_next, segment, config=cfg, progress=progress, **kwargs)
        if members > 1:
            ens = {"members": int(members), "member": k, "seed": int(cfg.seed)}
            model = model.replace_metadata(ensemble=ens)
        models.append(model)
        summaries.append(summary)
    return tuple(models), tuple(summaries)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"metadata value of type {type(o).__name__} is not JSON-serializable")


# --------------------------------------------------------------------------------------------
# Model file
# --------------------------------------------------------------------------------------------


class ModelFileError(ValueError):
    """A model file that is missing a part, corrupt, or of another format/version."""


def _check_values(
    path: Path, arrays: dict[str, NDArray[Any]], layers: int, prefix: str = ""
) -> None:
    """Refuse weights that cannot give a finite model: a non-numeric or non-finite weight,
    bias or normalizer entry, or a whitening standard deviation that is not positive (the
    inputs are divided by ``in_std``; ``out_std`` zero would make the model constant)."""
    names = [f"{prefix}{p}{i}" for i in range(layers) for p in ("W", "b")]
    names += [f"{prefix}norm_{k}" for k in _NORM_KEYS]
    for name in names:
        a = arrays[name]
        if a.dtype.kind not in "fiu":
            raise ModelFileError(f"{path}: array {name!r} has dtype {a.dtype}, not numbers")
        bad = ~np.isfinite(a)
        if bad.any():
            raise ModelFileError(
                f"{path}: array {name!r} has {int(bad.sum())} non-finite value(s) of {a.size} "
                f"(first at index {tuple(int(i) for i in np.argwhere(bad)[0])})"
            )
    for name in (f"{prefix}norm_in_std", f"{prefix}norm_out_std"):
        a = arrays[name]
        low = ~(a > 0)
        if low.any():
            raise ModelFileError(
                f"{path}: array {name!r} has {int(low.sum())} whitening std(s) <= 0 of {a.size} "
                f"(values {a[low][:4].tolist()}): the model cannot be normalised"
            )


_NORM_KEYS = ("in_mean", "in_std", "out_mean", "out_std", "delta_mask", "linear")

#: a one-step change larger than this many times a state's training span (+1) is no model
PREDICTION_SPAN_LIMIT = 1e3


def _check_prediction(
    path: Path,
    weights: Sequence[tuple[Any, Any]],
    norm: Normalizer,
    prefix: str,
    activation: str,
    coverage: Mapping[str, Any] | None,
) -> None:
    """Refuse a model whose one-step prediction over its own training data is not a number a
    vehicle could reach: :func:`mlp_apply` at the training coverage's minimum, mean and
    maximum of every channel (without a coverage, the whitening mean and mean +- std), each
    state's change must be finite and within :data:`PREDICTION_SPAN_LIMIT` times its span
    (+1). Catches weights or whitening scales that overflow (a weight of 1e300, a std of
    1e-300), which each entry alone does not show."""
    if activation not in ACTIVATIONS:
        raise ModelFileError(
            f"{path}: activation {activation!r} unknown; known {sorted(ACTIVATIONS)}"
        )
    mean, std = np.asarray(norm.in_mean, np.float64), np.asarray(norm.in_std, np.float64)
    lo = hi = mid = None
    if coverage is not None:
        try:
            lo, hi, mid = (np.asarray(coverage[k], dtype=np.float64)
                           for k in ("minimum", "maximum", "mean"))  # fmt: skip
        except (KeyError, TypeError, ValueError):
            lo = None
    if lo is None or lo.shape != mean.shape:
        mid, lo, hi = mean, mean - std, mean + std
    n = norm.out_mean.shape[0]
    pts = np.stack([lo, mid, hi])
    span = np.abs(hi - lo)[:n] + 1.0
    y = np.asarray(mlp_apply(weights, norm, pts[:, :n], pts[:, n:], activation=activation))
    with np.errstate(all="ignore"):
        change = np.abs(y - pts[:, :n])
        ok = np.isfinite(y) & (change <= PREDICTION_SPAN_LIMIT * span)
    if not ok.all():
        i, j = (int(v) for v in np.argwhere(~ok)[0])
        where = ("minimum", "mean", "maximum")[i]
        raise ModelFileError(
            f"{path}: {prefix or 'the '}model predicts a one-step change of {change[i, j]:.3g} "
            f"in state {j} at its training data's {where} (span {span[j] - 1:.3g}): overflowing "
            f"weights or whitening scales, not a usable model"
        )


def save(
    model: MLPModel,
    path: str | Path,
    *,
    overwrite: bool = True,
    members: Sequence[MLPModel] = (),
) -> Path:
    """Write ``model`` to one ``.npz``: arrays ``W{i}``, ``b{i}``, ``norm_*`` and ``metadata``
    (a JSON string with names, units, dt, activation, the model's metadata). Returns the path.

    An ensemble is ``model`` (member 0, the one :func:`load` returns and the MPC plans on)
    and ``members`` (members 1..K-1, written as arrays ``m{k}_W{i}``, ``m{k}_b{i}``,
    ``m{k}_norm_*``; the header's ``members`` is K); :func:`load_ensemble` reads them all.
    Members must have the model's names, dt, activation and layer shapes.

    The file is written atomically: to a temporary file in the same folder, then renamed over
    ``path`` (``os.replace``), so a reader never sees a half-written model and an interrupted
    save leaves the previous file as it was.

    Args:
        model: the model to write.
        path: destination, ending in ``.npz`` (parent folders are created).
        overwrite: when False, an existing ``path`` raises ``FileExistsError`` (naming it).

    Raises:
        ValueError: ``path`` does not end in ``.npz``, or a member does not match the model.
        FileExistsError: ``path`` exists and ``overwrite`` is False.
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"save: model files end in .npz, got {path}")
    shapes = [np.shape(a) for L in model.weights for a in L]
    for k, mem in enumerate(members, start=1):
        same = (mem.state_names, mem.control_names, mem.dt, mem.activation) == (
            model.state_names,
            model.control_names,
            model.dt,
            model.activation,
        )
        if not same or [np.shape(a) for L in mem.weights for a in L] != shapes:
            raise ValueError(
                f"save: ensemble member {k} differs from member 0 in names, dt, activation or "
                "layer shapes"
            )
    if not overwrite and path.exists():
        raise FileExistsError(f"{path}: model file exists (pass overwrite=True to replace it)")
    header = {
        "format": FORMAT,
        "state_names": list(model.state_names),
        "control_names": list(model.control_names),
        "state_units": list(model.state_units),
        "control_units": list(model.control_units),
        "dt": model.dt,
        "activation": model.activation,
        "layers": len(model.weights),
        "members": 1 + len(members),
        "metadata": model.metadata,
    }
    arrays: dict[str, NDArray[Any]] = {}
    for j, mem in enumerate((model, *members)):
        pre = f"m{j}_" if j else ""
        for i, (W, b) in enumerate(mem.weights):
            arrays[f"{pre}W{i}"] = np.asarray(W)
            arrays[f"{pre}b{i}"] = np.asarray(b)
        for k in _NORM_KEYS:
            arrays[f"{pre}norm_{k}"] = np.asarray(getattr(mem.normalizer, k))
    arrays["metadata"] = np.array(json.dumps(header, sort_keys=True))
    path.parent.mkdir(parents=True, exist_ok=True)
    # a fresh name in the same folder (same file system, so the rename is atomic); opened
    # with "x" so the file gets the usual permissions (umask), unlike tempfile.mkstemp's 0600
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with tmp.open("xb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        if not overwrite and path.exists():  # created meanwhile by someone else
            raise FileExistsError(f"{path}: model file exists (pass overwrite=True to replace it)")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def load(path: str | Path) -> MLPModel:
    """Read a model written by :func:`save` (bit-exact round trip); of an ensemble file,
    member 0 (the model the MPC plans on).

    Raises:
        FileNotFoundError: no such file (the message names it).
        ModelFileError: not an npz, no/garbled metadata, another format, missing arrays,
            shapes that do not match the names, non-finite weights or normalizer entries, or a
            whitening standard deviation (``in_std``, ``out_std``) that is not positive (the
            message names the file and the array).
    """
    arrays, header = _open(Path(path))
    return _read_member(Path(path), arrays, header, 0)


def load_ensemble(path: str | Path) -> tuple[MLPModel, ...]:
    """All ``K`` members of a model file (member 0 first, as :func:`load` returns it); a file
    of one model (every file written before ensembles) is an ensemble of ``K = 1``.

    Raises:
        FileNotFoundError, ModelFileError: as :func:`load`, for any member.
    """
    path = Path(path)
    arrays, header = _open(path)
    try:
        K = int(header.get("members", 1))
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: header 'members' is not an integer: {e}") from e
    if K < 1:
        raise ModelFileError(f"{path}: header 'members' is {K}, must be >= 1")
    return tuple(_read_member(path, arrays, header, k) for k in range(K))


def _open(path: Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """The arrays and the checked header of a model file (errors as :func:`load`)."""
    if path.is_dir():
        raise ModelFileError(f"{path}: a directory, not a model file (.npz)")
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic != b"PK\x03\x04":  # every .npz is a zip archive
        raise ModelFileError(
            f"{path}: not an nnilqr model (.npz, a zip archive): it starts with {magic!r}"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise ModelFileError(f"{path}: not a readable nnilqr model (.npz) file: {e}") from e
    if "metadata" not in arrays:
        raise ModelFileError(f"{path}: no 'metadata' entry; not an nnilqr model file")
    try:
        header = json.loads(str(arrays["metadata"][()]))
    except (json.JSONDecodeError, TypeError) as e:
        raise ModelFileError(f"{path}: metadata is not valid JSON: {e}") from e
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        fmt = header.get("format") if isinstance(header, dict) else None
        raise ModelFileError(f"{path}: format {fmt!r} is not {FORMAT!r} (incompatible model file)")
    return arrays, header


def _read_member(
    path: Path, arrays: dict[str, NDArray[Any]], header: dict[str, Any], member: int
) -> MLPModel:
    """Member ``member`` of an opened model file (arrays prefixed ``m{k}_`` for k > 0)."""
    pre = f"m{member}_" if member else ""
    try:
        layers = int(header["layers"])
        names = [f"{pre}W{i}" for i in range(layers)] + [f"{pre}b{i}" for i in range(layers)]
        names += [f"{pre}norm_{k}" for k in _NORM_KEYS]
        missing = [k for k in names if k not in arrays]
        if missing:
            raise ModelFileError(f"{path}: missing arrays {missing}")
        weights = tuple(
            (jnp.asarray(arrays[f"{pre}W{i}"]), jnp.asarray(arrays[f"{pre}b{i}"]))
            for i in range(layers)
        )
        norm = Normalizer(*(jnp.asarray(arrays[f"{pre}norm_{k}"]) for k in _NORM_KEYS))
        n, m = len(header["state_names"]), len(header["control_names"])
        for i, (W, b) in enumerate(weights):
            if W.ndim != 2 or b.shape != (W.shape[1],):
                raise ModelFileError(f"{path}: {pre}layer {i} has shapes {W.shape}, {b.shape}")
            if i > 0 and W.shape[0] != weights[i - 1][0].shape[1]:
                raise ModelFileError(f"{path}: {pre}layer {i} input {W.shape[0]} does not chain")
        shapes = ((n + m,), (n + m,), (n,), (n,), (n,), (n + m, n))
        for k, shape in zip(_NORM_KEYS, shapes, strict=True):
            if getattr(norm, k).shape != shape:
                raise ModelFileError(
                    f"{path}: {pre}norm_{k} has shape {getattr(norm, k).shape}, expected {shape}"
                )
        _check_values(path, arrays, layers, pre)
        coverage = header.get("metadata", {}).get("coverage")
        activation = str(header.get("activation", "relu"))
        _check_prediction(path, weights, norm, pre, activation, coverage)
        return MLPModel(
            weights=weights,
            normalizer=norm,
            state_names=tuple(header["state_names"]),
            control_names=tuple(header["control_names"]),
            dt=float(header["dt"]),
            state_units=tuple(header.get("state_units", ())),
            control_units=tuple(header.get("control_units", ())),
            activation=str(header.get("activation", "relu")),
            metadata_json=json.dumps(header.get("metadata", {}), sort_keys=True),
        )
    except ModelFileError:
        raise
    except (KeyError, ValueError, TypeError) as e:
        raise ModelFileError(f"{path}: incompatible model file: {e!r}") from e
