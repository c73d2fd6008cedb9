"""Least squares on the integrated equations: a common low-pass filter on both sides, decimation, whitening of the
residual, and the estimate's standard errors.

A problem is one or more blocks of equations sampled together (the mechanics; the two chambers), given per
segment as Y (rows × blocks) and X (rows × blocks × parameters).

1. Both sides of every interval's equation pass through the same filter L(z), restarted (zero state) at every
   segment: L is linear, so L(y) = L(X)·θ holds exactly from the first sample and no transient needs dropping.
   L is a 4th-order Butterworth low-pass with its cutoff at fs/(2·decimation), above the band that carries θ,
   times a first-order low-pass at fs/500 (2 Hz at 1 kHz), an integrator above its corner: the left side of each
   equation is the increment of a measured state, its sensor noise n_k+1 − n_k, with a spectrum rising as ω²
   from a zero at 0 Hz, and the integrator makes it white again in the band.
2. Every decimation-th filtered row is kept: the rows are then as far apart as the filter's bandwidth allows.
3. What colour is left (the integrated noise of the regressors, the filter's roll-off, the velocity's noise in
   both chambers at once) goes with a second filter estimated from the data: a vector AR model of a first
   ordinary fit's residual, with the Cholesky factor of its innovations' covariance, makes the blocks' residuals
   white and uncorrelated with each other, and both sides pass through it (Cochrane-Orcutt, feasible generalised
   least squares). It also weights each chamber by its own noise, so both count alike. An AR model alone cannot
   whiten the increments' zero at 0 Hz: without the integrator the standard errors of θ2 came out 13 % small.
4. The whitened system is solved with its columns scaled to unit norm; the condition number of that matrix tells
   whether the data excite every direction. Standard errors come from σ²(ΦᵀΦ)⁻¹, intervals from Student's t.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy import signal, stats

BUTTERWORTH_ORDER = 4
INTEGRATOR_CORNER = 1 / 500  # of the sample rate
CONFIDENCE = 0.95

Rows = tuple[np.ndarray, np.ndarray]  # (Y, X) of one segment: rows × blocks, rows × blocks × parameters


@dataclass(frozen=True)
class Fit:
    """The estimate of one least-squares problem: `names` in column order, their standard errors, the 95 %
    interval, the correlation of the estimates, the condition number of the column-scaled whitened matrix, the
    rows it used, and each block's residual lag-1 autocorrelation after the filter (`lag1_filtered`) and after
    the whitening (`lag1_whitened`, near 0 when the standard errors hold)."""

    names: tuple[str, ...]
    estimate: np.ndarray
    standard_error: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    correlation: np.ndarray
    condition_number: float
    rows: int
    lag1_filtered: dict[str, float]
    lag1_whitened: dict[str, float]

    def value(self, name: str) -> float:
        return float(self.estimate[self.names.index(name)])


def filtered_rows(segments: Sequence[Rows], decimation: int) -> list[Rows]:
    """Each segment's (Y, X) through L(z), every decimation-th row kept (steps 1, 2)."""
    pole = np.exp(-2 * np.pi * INTEGRATOR_CORNER)
    sos = np.vstack([signal.butter(BUTTERWORTH_ORDER, 1.0 / decimation, output="sos"),  # cutoff fs/(2·decimation)
                     [1 - pole, 0.0, 0.0, 1.0, -pole, 0.0]])
    keep = slice(decimation - 1, None, decimation)
    return [(signal.sosfilt(sos, Y, axis=0)[keep], signal.sosfilt(sos, X, axis=0)[keep]) for Y, X in segments]


def _solve(y: np.ndarray, X: np.ndarray):
    """Column-scaled least squares: estimate, (ΦᵀΦ)⁻¹ in the original units (inf where the data leave a direction
    undetermined), residual and the scaled condition number."""
    scale = np.linalg.norm(X, axis=0)
    scale[scale == 0] = 1.0
    u, s, vt = np.linalg.svd(X / scale, full_matrices=False)
    resolved = s > s[0] * 1e-12
    inv = np.where(resolved, 1.0 / np.where(resolved, s, 1.0), 0.0)
    theta = (vt.T * inv) @ (u.T @ y) / scale
    unscaled = (vt.T * inv ** 2) @ vt / np.outer(scale, scale)
    undetermined = (np.abs(vt[~resolved]) > 1e-9).any(axis=0)
    unscaled[undetermined, :] = unscaled[:, undetermined] = np.inf
    condition = float(s[0] / s[-1]) if resolved.all() else np.inf
    return theta, unscaled, condition


def _stacked(rows: Sequence[Rows]) -> tuple[np.ndarray, np.ndarray]:
    return (np.concatenate([Y.ravel() for Y, _ in rows]),
            np.vstack([X.reshape(-1, X.shape[-1]) for _, X in rows]))


def _residuals(rows: Sequence[Rows], theta: np.ndarray) -> list[np.ndarray]:
    return [Y - X @ theta for Y, X in rows]


def lag1(residuals: Sequence[np.ndarray]) -> np.ndarray:
    """Lag-1 autocorrelation of each block (column) of residual segments, pairs within a segment only."""
    num = sum((r[:-1] * r[1:]).sum(axis=0) for r in residuals)
    den = sum((r * r).sum(axis=0) for r in residuals)
    return num / np.where(den > 0, den, 1.0)


def _lagged(Z: np.ndarray, order: int) -> np.ndarray:
    """[Z_t−1, …, Z_t−order] side by side for t = order … n − 1 (Z: rows × blocks, or × parameters after)."""
    n = len(Z)
    return np.concatenate([Z[order - j - 1:n - j - 1] for j in range(order)], axis=1)


def _whitener(residuals: Sequence[np.ndarray], order: int) -> tuple[np.ndarray, np.ndarray]:
    """A vector AR(order) model of the residual segments (rows × blocks), fitted by least squares: its
    coefficients A (order·blocks × blocks) and the inverse Cholesky factor of its innovations' covariance."""
    lagged = np.vstack([_lagged(r, order) for r in residuals])
    target = np.vstack([r[order:] for r in residuals])
    a = np.linalg.lstsq(lagged, target, rcond=None)[0]
    innovations = target - lagged @ a
    covariance = innovations.T @ innovations / len(innovations)
    return a, np.linalg.inv(np.linalg.cholesky(covariance))


def _whiten(rows: Sequence[Rows], a: np.ndarray, unmix: np.ndarray, order: int) -> list[Rows]:
    """(Y, X) through the whitening filter: e_t − Σ A_jᵀ e_t−j, then the inverse Cholesky factor."""
    def white(Z):  # Z: rows × blocks
        return (Z[order:] - _lagged(Z, order) @ a) @ unmix.T
    return [(white(Y), np.stack([white(X[:, :, c]) for c in range(X.shape[2])], axis=2)) for Y, X in rows]


def fit(segments: Sequence[Rows], names: Sequence[str], blocks: Sequence[str], *, decimation: int,
        whitening_order: int) -> Fit:
    """Estimates the parameters `names` from per-segment (Y, X) of the integrated equations, the columns of Y
    the `blocks` (e.g. 'chamber 1', 'chamber 2'); steps 1-4 of the module's docstring."""
    filtered = filtered_rows(segments, decimation)
    theta, _, _ = _solve(*_stacked(filtered))
    first = _residuals(filtered, theta)
    whitened = _whiten(filtered, *_whitener(first, whitening_order), whitening_order)
    y, X = _stacked(whitened)
    theta, unscaled, condition = _solve(y, X)
    residual = y - X @ theta
    dof = len(y) - len(theta)
    sigma2 = float(residual @ residual) / dof
    se = np.sqrt(np.diag(unscaled) * sigma2)
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, dof) * se
    with np.errstate(invalid="ignore"):
        correlation = unscaled / np.sqrt(np.outer(np.diag(unscaled), np.diag(unscaled)))
    return Fit(tuple(names), theta, se, theta - half, theta + half, correlation, condition, len(y),
               dict(zip(blocks, lag1(first).tolist())), dict(zip(blocks, lag1(_residuals(whitened, theta)).tolist())))
