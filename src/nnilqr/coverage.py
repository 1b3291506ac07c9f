"""Coverage of a dynamics model's training data: where the learned model may be trusted.

A :class:`Coverage` summarises the training pairs' inputs ``z = (x, u)`` (``d = n + m``
channels) in two ways:

- per-channel ranges: minimum, maximum and the 1 % / 99 % quantiles;
- a density model on the whitened inputs, giving an out-of-distribution (OOD) score per
  sample. Two methods:

  - ``"knn"`` (default): the mean Euclidean distance to the ``k`` nearest of a subsample of
    the whitened training points (the points are stored, ``[P, d]``);
  - ``"gmm"``: the negative log-likelihood under a Gaussian mixture (scikit-learn, full
    covariances; weights, means and Cholesky factors of the precisions are stored).

  The raw score is calibrated on held-out blocks of the training data (contiguous chunks,
  never fitted on): ``score = raw / raw_q`` with ``raw_q`` the ``quantile`` (0.99) of the
  held-out raw scores, so ``score > 1`` means "outside": about 1 % of in-distribution samples
  score above 1. For the GMM the raw score is the NLL shifted to be positive.

The score of one sample is cheap numpy (:meth:`Coverage.score_one`: ``P`` distances in ``d``
dimensions), for use in a control loop. :meth:`Coverage.to_dict` / :meth:`from_dict` give a
JSON-ready form stored in a model file's metadata.

This module is a foundation: it imports numpy and scikit-learn only, nothing of ``nnilqr``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["METHODS", "Coverage", "dataset_coverage", "fit_coverage"]

METHODS = ("knn", "gmm")
"""Density models of :func:`fit_coverage`."""

_CHUNK = 4096  # rows per block of the batched kNN distance computation


def _knn_raw(Z: NDArray[np.float64], P: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """Mean distance of each row of ``Z [K, d]`` to its ``k`` nearest rows of ``P [P, d]``,
    ``[K]`` (both whitened)."""
    k = min(k, P.shape[0])
    out = np.empty(Z.shape[0])
    p2 = np.sum(P * P, axis=1)
    for i in range(0, Z.shape[0], _CHUNK):
        z = Z[i : i + _CHUNK]
        d2 = np.sum(z * z, axis=1)[:, None] + p2[None, :] - 2.0 * z @ P.T
        np.maximum(d2, 0.0, out=d2)
        near = np.partition(d2, k - 1, axis=1)[:, :k]
        out[i : i + _CHUNK] = np.mean(np.sqrt(near), axis=1)
    return out


def _gmm_nll(
    Z: NDArray[np.float64],
    weights: NDArray[np.float64],
    means: NDArray[np.float64],
    prec_chol: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Negative log-likelihood ``[K]`` of ``Z [K, d]`` under a full-covariance mixture:
    ``weights [C]``, ``means [C, d]``, ``prec_chol [C, d, d]`` (Cholesky factors of the
    precisions, scikit-learn's ``precisions_cholesky_``)."""
    d = Z.shape[1]
    # log N(z | mu, Sigma) = -d/2 log 2pi + log det(L) - |(z - mu) L|^2 / 2, Sigma^-1 = L L^T
    y = np.einsum("kd,cde->kce", Z, prec_chol) - np.einsum("cd,cde->ce", means, prec_chol)[None]
    logdet = np.sum(np.log(np.diagonal(prec_chol, axis1=1, axis2=2)), axis=1)
    logp = -0.5 * d * math.log(2 * math.pi) + logdet[None] - 0.5 * np.sum(y * y, axis=2)
    logp = logp + np.log(weights)[None]
    top = np.max(logp, axis=1, keepdims=True)
    return -(top[:, 0] + np.log(np.sum(np.exp(logp - top), axis=1)))


@dataclass(frozen=True, eq=False)
class Coverage:
    """The training distribution of a model's inputs ``z = (x, u)``, ``d`` channels.

    Attributes:
        names: the ``d`` channel names, states first, then commands.
        units: their units (``d`` strings, may be empty strings).
        minimum, maximum: ``[d]`` ranges of the training data.
        q_low, q_high: ``[d]`` its 1 % and 99 % quantiles.
        mean, std: ``[d]`` whitening of the density model (``std > 0``).
        method: ``"knn"`` or ``"gmm"``.
        params: the density model's arrays: ``{"points": [P, d]}`` (kNN, whitened) or
            ``{"weights": [C], "means": [C, d], "prec_chol": [C, d, d]}`` (GMM).
        k: neighbours of the kNN score.
        offset: subtracted from the GMM NLL so that raw scores are positive (0 for kNN).
        scale: the calibration: raw score at ``quantile`` of held-out training samples.
        quantile: the calibration quantile (0.99).
        n_train: training samples summarised.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    minimum: NDArray[np.float64]
    maximum: NDArray[np.float64]
    q_low: NDArray[np.float64]
    q_high: NDArray[np.float64]
    mean: NDArray[np.float64]
    std: NDArray[np.float64]
    method: str
    params: dict[str, NDArray[np.float64]]
    k: int = 10
    offset: float = 0.0
    scale: float = 1.0
    quantile: float = 0.99
    n_train: int = 0

    def __post_init__(self) -> None:
        d = len(self.names)
        if d == 0 or len(self.units) != d:
            raise ValueError(f"Coverage: {d} names and {len(self.units)} units")
        for name in ("minimum", "maximum", "q_low", "q_high", "mean", "std"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != (d,) or not np.all(np.isfinite(a)):
                raise ValueError(f"Coverage.{name} must be [{d}] finite, got shape {a.shape}")
            object.__setattr__(self, name, a)
        if not np.all(self.std > 0):
            raise ValueError(f"Coverage.std must be positive, got {self.std}")
        if self.method not in METHODS:
            raise ValueError(f"Coverage.method must be one of {METHODS}, got {self.method!r}")
        need = ("points",) if self.method == "knn" else ("weights", "means", "prec_chol")
        params = {}
        for key in need:
            if key not in self.params:
                raise ValueError(f"Coverage: method {self.method!r} needs params[{key!r}]")
            a = np.asarray(self.params[key], dtype=np.float64)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"Coverage.params[{key!r}] has non-finite values")
            params[key] = a
        if self.method == "knn" and (params["points"].ndim != 2 or params["points"].shape[1] != d):
            raise ValueError(f"Coverage: points must be [P, {d}], got {params['points'].shape}")
        object.__setattr__(self, "params", params)
        if self.method == "gmm":  # constants of the single-sample score (score_one)
            L = params["prec_chol"]
            const = np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
            const += np.log(params["weights"]) - 0.5 * d * math.log(2 * math.pi)
            object.__setattr__(
                self, "_one", (L, np.einsum("cd,cde->ce", params["means"], L), const)
            )
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"Coverage.scale must be positive, got {self.scale}")
        if self.k < 1:
            raise ValueError(f"Coverage.k must be >= 1, got {self.k}")

    @property
    def d(self) -> int:
        """Number of channels."""
        return len(self.names)

    def _z(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        z = np.concatenate(
            [np.atleast_2d(np.asarray(x, float)), np.atleast_2d(np.asarray(u, float))], axis=1
        )
        if z.shape[1] != self.d:
            raise ValueError(f"Coverage: got {z.shape[1]} channels (x, u), expected {self.d}")
        return z

    def raw(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Uncalibrated density score ``[K]`` of ``x [K, n]``, ``u [K, m]`` (larger: rarer)."""
        w = (self._z(x, u) - self.mean) / self.std
        bad = ~np.all(np.isfinite(w), axis=1)
        w[bad] = 0.0
        p = self.params
        if self.method == "knn":
            r = _knn_raw(w, p["points"], self.k)
        else:
            r = _gmm_nll(w, p["weights"], p["means"], p["prec_chol"]) - self.offset
        r[bad] = np.inf
        return r

    def score(self, x: ArrayLike, u: ArrayLike) -> NDArray[np.float64]:
        """Calibrated OOD score ``[K]`` of ``x [K, n]``, ``u [K, m]``: ``> 1`` is outside
        (about ``1 - quantile`` of in-distribution samples); ``inf`` for a non-finite row."""
        return self.raw(x, u) / self.scale

    def score_one(self, x: ArrayLike, u: ArrayLike) -> float:
        """:meth:`score` of one sample ``x [n]``, ``u [m]`` (a float; a few numpy calls for
        the GMM, for use once per control period)."""
        if self.method != "gmm":
            return float(self.score(x, u)[0])
        z = np.concatenate([np.asarray(x, np.float64).ravel(), np.asarray(u, np.float64).ravel()])
        if z.shape != (self.d,):
            raise ValueError(f"Coverage: got {z.shape[0]} channels (x, u), expected {self.d}")
        w = (z - self.mean) / self.std
        if not np.all(np.isfinite(w)):
            return math.inf
        L, mL, const = self._one
        y = w @ L - mL  # [C, d]
        logp = const - 0.5 * np.einsum("ce,ce->c", y, y)
        top = logp.max()
        nll = -(top + math.log(float(np.exp(logp - top).sum())))
        return (nll - self.offset) / self.scale

    def outside_ranges(
        self, x: ArrayLike, u: ArrayLike, *, quantiles: bool = False
    ) -> NDArray[np.bool_]:
        """``[K, d]`` True where a channel lies outside the training [min, max] (or the
        1-99 % quantile range with ``quantiles``)."""
        z = self._z(x, u)
        lo, hi = (self.q_low, self.q_high) if quantiles else (self.minimum, self.maximum)
        return ~((z >= lo) & (z <= hi))

    def summary(self, x: ArrayLike, u: ArrayLike) -> dict[str, Any]:
        """How much of ``x [K, n]``, ``u [K, m]`` lies outside: the fractions of samples with a
        channel outside the training range, above the score threshold, per channel, and the
        score's quantiles. JSON-ready."""
        out = self.outside_ranges(x, u)
        s = self.score(x, u)
        K = int(s.size)
        fin = s[np.isfinite(s)]
        return {
            "samples": K,
            "outside_range_fraction": float(out.any(axis=1).mean()) if K else 0.0,
            "outside_range_fraction_per_channel": {
                n: float(out[:, i].mean()) if K else 0.0 for i, n in enumerate(self.names)
            },
            "ood_fraction": float(np.mean(s > 1.0)) if K else 0.0,
            "score_median": float(np.median(fin)) if fin.size else None,
            "score_p95": float(np.quantile(fin, 0.95)) if fin.size else None,
            "score_max": float(np.max(fin)) if fin.size else None,
        }

    def rows(self) -> list[dict[str, Any]]:
        """One JSON-ready dict per channel: name, unit, min, q01, q99, max."""
        return [
            {
                "channel": n,
                "unit": self.units[i],
                "min": float(self.minimum[i]),
                "q01": float(self.q_low[i]),
                "q99": float(self.q_high[i]),
                "max": float(self.maximum[i]),
            }
            for i, n in enumerate(self.names)
        ]

    def rich_table(self, title: str = "training coverage") -> Any:
        """A rich table of :meth:`rows`, with the density model in the caption."""
        from rich.table import Table

        t = Table(title=f"{title} ({self.n_train} samples)")
        for col in ("channel", "unit", "min", "1 %", "99 %", "max"):
            t.add_column(col, justify="left" if col in ("channel", "unit") else "right")
        for r in self.rows():
            t.add_row(
                r["channel"], r["unit"] or "-",
                *(f"{r[k]:.4g}" for k in ("min", "q01", "q99", "max")),
            )  # fmt: skip
        size = (
            self.params["points"].shape[0] if self.method == "knn" else self.params["weights"].size
        )
        what = (
            f"kNN k={self.k}, {size} points" if self.method == "knn" else f"GMM {size} components"
        )
        t.caption = f"OOD score ({what}) > 1: beyond {self.quantile:.0%} of held-out training data"
        return t

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (arrays as nested lists); :meth:`from_dict` inverts it exactly."""
        return {
            "names": list(self.names),
            "units": list(self.units),
            "minimum": self.minimum.tolist(),
            "maximum": self.maximum.tolist(),
            "q_low": self.q_low.tolist(),
            "q_high": self.q_high.tolist(),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "method": self.method,
            "params": {k: v.tolist() for k, v in self.params.items()},
            "k": self.k,
            "offset": self.offset,
            "scale": self.scale,
            "quantile": self.quantile,
            "n_train": self.n_train,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Coverage:
        """The inverse of :meth:`to_dict`; raises ``ValueError`` on a malformed dict."""
        try:
            return cls(
                names=tuple(d["names"]),
                units=tuple(d["units"]),
                minimum=np.asarray(d["minimum"], float),
                maximum=np.asarray(d["maximum"], float),
                q_low=np.asarray(d["q_low"], float),
                q_high=np.asarray(d["q_high"], float),
                mean=np.asarray(d["mean"], float),
                std=np.asarray(d["std"], float),
                method=str(d["method"]),
                params={k: np.asarray(v, float) for k, v in d["params"].items()},
                k=int(d.get("k", 10)),
                offset=float(d.get("offset", 0.0)),
                scale=float(d["scale"]),
                quantile=float(d.get("quantile", 0.99)),
                n_train=int(d.get("n_train", 0)),
            )
        except (KeyError, TypeError, AttributeError) as e:
            raise ValueError(f"coverage: malformed coverage entry: {e!r}") from e


def _calibration_rows(
    K: int, fraction: float, chunks: int, rng: np.random.Generator
) -> NDArray[np.bool_]:
    """``[K]`` True for the rows of ``round(fraction * chunks)`` random contiguous chunks of
    ``chunks`` equal ones (whole blocks, so calibration rows are not neighbours in time of
    the reference rows)."""
    edges = np.linspace(0, K, chunks + 1).astype(int)
    pick = rng.choice(chunks, size=max(1, round(fraction * chunks)), replace=False)
    mask = np.zeros(K, dtype=bool)
    for c in pick:
        mask[edges[c] : edges[c + 1]] = True
    return mask


def fit_coverage(
    x: ArrayLike,
    u: ArrayLike,
    *,
    names: Sequence[str],
    units: Sequence[str] | None = None,
    method: str = "knn",
    k: int = 10,
    max_points: int = 2000,
    components: int = 8,
    quantile: float = 0.99,
    calibration_fraction: float = 0.2,
    chunks: int = 20,
    seed: int = 0,
) -> Coverage:
    """Summarise training inputs ``x [K, n]``, ``u [K, m]`` (rows in time order).

    Args:
        x, u: the training states and commands.
        names: ``n + m`` channel names (states then commands); units: their units.
        method: ``"knn"`` or ``"gmm"`` (see the module docstring).
        k: neighbours of the kNN score; max_points: reference points kept (even subsample).
        components: mixture components of the GMM.
        quantile: calibration quantile (score 1 there).
        calibration_fraction: share of the rows, as ``chunks`` contiguous chunks, held out
            from the density model to calibrate it.
        seed: seed of the chunk choice and the GMM.

    Returns:
        the :class:`Coverage`; its ranges cover all rows.

    Raises:
        ValueError: shapes, non-finite values, fewer than ``4 * chunks`` rows, a bad option.
    """
    X = np.atleast_2d(np.asarray(x, dtype=np.float64))
    U = np.atleast_2d(np.asarray(u, dtype=np.float64))
    if X.ndim != 2 or U.ndim != 2 or X.shape[0] != U.shape[0]:
        raise ValueError(f"fit_coverage: x {X.shape} and u {U.shape} must be [K, n], [K, m]")
    Z = np.concatenate([X, U], axis=1)
    K, d = Z.shape
    if len(names) != d:
        raise ValueError(f"fit_coverage: {len(names)} names for {d} channels")
    units = tuple(units) if units is not None else ("",) * d
    if len(units) != d:
        raise ValueError(f"fit_coverage: {len(units)} units for {d} channels")
    if method not in METHODS:
        raise ValueError(f"fit_coverage: method must be one of {METHODS}, got {method!r}")
    if not 0.5 < quantile < 1.0:
        raise ValueError(f"fit_coverage: quantile must lie in (0.5, 1), got {quantile}")
    if not 0.0 < calibration_fraction < 1.0:
        raise ValueError("fit_coverage: calibration_fraction must lie in (0, 1)")
    if not np.all(np.isfinite(Z)):
        raise ValueError("fit_coverage: non-finite values in x or u")
    if K < 4 * chunks:
        raise ValueError(f"fit_coverage: {K} samples, need at least {4 * chunks}")
    rng = np.random.default_rng(seed)
    mean = Z.mean(axis=0)
    std = Z.std(axis=0)
    std = np.where(std > 1e-9 * np.maximum(np.abs(mean), 1.0), std, 1.0)
    W = (Z - mean) / std
    cal = _calibration_rows(K, calibration_fraction, chunks, rng)
    ref = W[~cal]
    offset = 0.0
    if method == "knn":
        if ref.shape[0] > max_points:
            ref = ref[np.linspace(0, ref.shape[0] - 1, max_points).round().astype(int)]
        params = {"points": ref}
        raw_cal = _knn_raw(W[cal], ref, k)
    else:
        from sklearn.mixture import GaussianMixture

        gm = GaussianMixture(components, covariance_type="full", reg_covar=1e-4, random_state=seed)
        gm.fit(ref)
        params = {
            "weights": gm.weights_,
            "means": gm.means_,
            "prec_chol": gm.precisions_cholesky_,
        }
        offset = float(np.min(_gmm_nll(ref, **params))) - 1.0
        raw_cal = _gmm_nll(W[cal], **params) - offset
    scale = float(np.quantile(raw_cal, quantile))
    if not (math.isfinite(scale) and scale > 0):
        scale = 1.0
    return Coverage(
        names=tuple(names), units=units,
        minimum=Z.min(axis=0), maximum=Z.max(axis=0),
        q_low=np.quantile(Z, 0.01, axis=0), q_high=np.quantile(Z, 0.99, axis=0),
        mean=mean, std=std, method=method, params=params, k=k, offset=offset, scale=scale,
        quantile=quantile, n_train=K,
    )  # fmt: skip


def dataset_coverage(ds: Any) -> Coverage:
    """The training coverage a model file stores: :func:`fit_coverage` of a data set's
    ``x [K, n]``, ``u [K, m]`` (``logs.Dataset``: names from ``state_names`` and
    ``control_names``, units from ``units``) with the GMM density, calibrated on up to 20
    held-out chunks."""
    units = dict(ds.units)
    names = [*ds.state_names, *ds.control_names]
    return fit_coverage(
        ds.x, ds.u, names=names, units=[units.get(c, "") for c in names], method="gmm",
        chunks=max(2, min(20, len(ds) // 50)),
    )  # fmt: skip
