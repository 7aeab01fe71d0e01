"""The ensemble's combination of calibrated members (numpy only): inverse-variance or generalised-least-squares
weights by the correlation of the members' errors, that correlation itself, and the ensemble's own features.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["combine", "ensemble_features", "member_correlation"]


def combine(
    centers: np.ndarray, sigmas: np.ndarray, correlation: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse-variance combination per crop over members (NaN members are skipped).

    ``centers``, ``sigmas``: ``(M, K)`` log-volumes and their stds for K members → ``center (M,)``, ``sigma (M,)``
    and ``spread (M,)`` (the weighted std of the members around the combination: 0 when they agree). Rows with
    no member are NaN.

    Without ``correlation`` the members count as independent: weights ``1/σ²``, ``σ = 1/sqrt(Σ 1/σ²)``. With it
    (``(K, K)``, the correlation of the members' standardised errors, `member_correlation`) each crop takes the
    generalised-least-squares weights of its answering members, ``w ∝ Σ⁻¹·1`` with ``Σ = D·R·D``: two members
    that err together count as less than two, so a third, independent one keeps its say. A negative weight (a
    member much like a better one) is set to 0 and the rest renormalised; ``σ = sqrt(wᵀΣw)``.
    """
    centers = np.asarray(centers, dtype=np.float64)
    sigmas = np.asarray(sigmas, dtype=np.float64)
    usable = np.isfinite(centers) & np.isfinite(sigmas) & (sigmas > 0)
    safe_sigma = np.where(usable, sigmas, 1.0)
    values = np.where(usable, centers, 0.0)
    if correlation is None:
        weights = np.where(usable, 1.0 / safe_sigma**2, 0.0)
        total = weights.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            sigma = 1.0 / np.sqrt(total)
            weights = weights / total[:, None]
    else:
        weights, sigma = _correlated_weights(usable, safe_sigma, np.asarray(correlation, dtype=np.float64))
        total = weights.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        center = (weights * values).sum(1)
        spread = np.sqrt((weights * (values - center[:, None]) ** 2).sum(1))
    none = ~usable.any(1)
    return (np.where(none, np.nan, center), np.where(none, np.nan, sigma), np.where(none, np.nan, spread))


def _correlated_weights(usable: np.ndarray, sigmas: np.ndarray, correlation: np.ndarray):
    """`combine`'s GLS weights ``(M, K)`` (rows summing to 1; 0 for members that did not answer) and σ ``(M,)``,
    one small solve per pattern of answering members."""
    rows, members = usable.shape
    if correlation.shape != (members, members):
        raise ValueError(f"a correlation of shape {correlation.shape} for {members} members")
    weights = np.zeros((rows, members))
    sigma = np.full(rows, np.nan)
    for pattern in np.unique(usable, axis=0):
        if not pattern.any():
            continue
        at = np.flatnonzero((usable == pattern).all(1))
        keep = np.flatnonzero(pattern)
        inverse_std = 1.0 / sigmas[np.ix_(at, keep)]  # (m, k)
        precision = np.linalg.inv(correlation[np.ix_(keep, keep)])  # R⁻¹; Σ⁻¹ = D⁻¹ R⁻¹ D⁻¹
        raw = inverse_std * (inverse_std @ precision.T)  # Σ⁻¹·1, per crop
        raw = np.maximum(raw, 0.0)
        raw = np.where(raw.sum(1, keepdims=True) > 0, raw, inverse_std**2)  # all clipped: back to 1/σ²
        w = raw / raw.sum(1, keepdims=True)
        scaled = w / inverse_std  # w·σ
        sigma[at] = np.sqrt(np.einsum("mi,ij,mj->m", scaled, correlation[np.ix_(keep, keep)], scaled))
        weights[np.ix_(at, keep)] = w
    return weights, sigma


def member_correlation(centers: np.ndarray, sigmas: np.ndarray, log_true: np.ndarray, shrink: float = 0.1):
    """``(K, K)`` correlation of the members' standardised errors ``(centre − log true) / σ`` over the crops where
    all of them answered (each clipped to ±4 so one blow-up does not decide it), shrunk by ``shrink`` towards the
    identity (a small calibration split should not make the members look more alike than they are); the identity
    where fewer than 30 crops have every member."""
    centers = np.asarray(centers, dtype=np.float64)
    members = centers.shape[1]
    errors = (centers - np.asarray(log_true, dtype=np.float64)[:, None]) / np.asarray(sigmas, dtype=np.float64)
    errors = errors[np.isfinite(errors).all(1)]
    if len(errors) < 30 or members < 2:
        return np.eye(members)
    correlation = np.corrcoef(np.clip(errors, -4.0, 4.0), rowvar=False)
    correlation = (1.0 - shrink) * np.nan_to_num(correlation) + shrink * np.eye(members)
    np.fill_diagonal(correlation, 1.0)
    return correlation


def ensemble_features(sigma: np.ndarray, spread: np.ndarray, members: np.ndarray, base: Mapping) -> dict:
    """The ensemble's own calibration features: log of the combined σ, the members' spread over it, how many
    members answered, and the crop's distance and point count from ``base``."""
    sigma = np.asarray(sigma, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "log_sigma": np.log(sigma),
            "disagreement": np.asarray(spread) / sigma,
            "members": np.asarray(members, dtype=np.float64),
            "log_distance": np.asarray(base["log_distance"], dtype=np.float64),
            "log_points": np.asarray(base["log_points"], dtype=np.float64),
        }
