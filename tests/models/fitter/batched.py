"""The hard fitter's numpy operations (one crop each) behind batched torch signatures, so that their tests can hold
them to the torch references of `tests.models.fitter.naive` on whole batches: each function loops over the batch
and calls the numpy operation on one crop, nothing else."""

from __future__ import annotations

import numpy as np
import torch

from greenhouse_vision.models.fitter import refine, scoring, segment


def _np(tensor) -> np.ndarray:
    return tensor.detach().cpu().double().numpy() if isinstance(tensor, torch.Tensor) else np.asarray(tensor)


def _ray(ray, b):
    """One cloud's ``(origin, grazing, lateral)`` from a batched `naive.RayNoise`, None where it is not in use."""
    if ray is None or not bool(ray.use[b]) or ray.grazing >= 1:
        return None
    return _np(ray.origin[b]), float(ray.grazing), float(ray.lateral)


def squared_residuals(design, coefficients, residual, ray=None):
    rows = [scoring.squared_residuals(_np(design[b]), _np(coefficients[b]), residual, _ray(ray, b))
            for b in range(len(design))]  # fmt: skip
    return torch.from_numpy(np.stack(rows))


def score_hypotheses(design, coefficients, threshold_sq, residual, marginal=False, ray=None):
    keys, counts = [], []
    for b in range(len(design)):
        key, count = scoring.score_hypotheses(
            _np(design[b]), _np(coefficients[b]), float(threshold_sq[b]), residual, marginal, _ray(ray, b)
        )
        keys.append(key)
        counts.append(count)
    return torch.from_numpy(np.stack(keys)), torch.from_numpy(np.stack(counts)).long()


def inlier_mask(design, coefficients, threshold_sq, residual, ray=None):
    residual_sq = squared_residuals(design, coefficients, residual, ray)
    return residual_sq < threshold_sq.view(-1, 1, 1).double()


def refit_weights(design, coefficients, threshold_sq, residual, marginal, ray=None):
    rows = [scoring.refit_weights(_np(design[b]), _np(coefficients[b]), float(threshold_sq[b]), residual, marginal,
                                  _ray(ray, b)) for b in range(len(design))]  # fmt: skip
    return torch.from_numpy(np.stack(rows))


def axis_filter(coefficients, spread, scale, *bounds):
    """(the numpy filter takes any leading shape: the batch as it is)"""
    from greenhouse_vision.models.fitter.algebra import axis_filter as numpy_axis_filter

    return torch.from_numpy(numpy_axis_filter(_np(coefficients), _np(spread), _np(scale), *bounds))


def weighted_refit(design, weights):
    out = [scoring.weighted_refit(_np(design[b]), _np(weights[b])) for b in range(len(design))]
    return torch.from_numpy(np.stack([c for c, _ in out])), torch.from_numpy(np.stack([ok for _, ok in out]))


def crop_window(points, mask):
    """(the numpy op takes the crop's finite points, as the fitter gives them)"""
    rows = []
    for b in range(len(points)):
        cloud = _np(points[b])
        rows.append(scoring.crop_window(cloud, _np(mask[b]).astype(bool) & np.isfinite(cloud).all(-1)))
    return torch.from_numpy(np.stack(rows))


def extent_filter(coefficients, centroid, scale, window, max_extent):
    rows = []
    for b in range(len(coefficients)):
        if not np.isfinite(_np(window[b])).all():  # the fitter bounds nothing without a window
            rows.append(np.ones(coefficients.shape[1], bool))
            continue
        rows.append(scoring.extent_filter(_np(coefficients[b]), _np(centroid[b]), float(scale[b]), _np(window[b]),
                                          max_extent))  # fmt: skip
    return torch.from_numpy(np.stack(rows))


def geometric_refine(points, design, start, use, scale_sq, iterations=6):
    out = []
    for b in range(len(points)):
        keep = _np(use[b]).astype(bool)
        out.append(refine.geometric_refine(_np(points[b])[keep], _np(design[b])[keep], _np(start[b]),
                                           float(scale_sq[b]), iterations))  # fmt: skip
    return torch.from_numpy(np.stack([t for t, _ in out])), torch.tensor([ok for _, ok in out])


def roundness_shrink(points, design, theta, use, view, prior, noise):
    out = []
    for b in range(len(points)):
        keep = _np(use[b]).astype(bool)
        out.append(refine.roundness_shrink(_np(points[b])[keep], _np(design[b])[keep], _np(theta[b]), _np(view[b]),
                                           prior, noise))  # fmt: skip
    return torch.tensor([s for s, _ in out], dtype=torch.float64), torch.tensor([ok for _, ok in out])


def scale_along(theta, view, log_scale):
    rows = [refine.scale_along(_np(theta[b]), _np(view[b]), float(log_scale[b])) for b in range(len(theta))]
    return torch.from_numpy(np.stack(rows))


def central_components(points, mask=None, radius_factor=3.0, central_fraction=0.5, neighbours=12, max_rounds=200,
                       max_points=256, candidates=1):  # fmt: skip
    rows = []
    for b in range(len(points)):
        own = None if mask is None else _np(mask[b]).astype(bool)
        rows.append(segment.central_components(_np(points[b]), own, radius_factor, central_fraction, neighbours,
                                               max_rounds, max_points, candidates))  # fmt: skip
    return torch.from_numpy(np.stack(rows))


def central_component(points, mask=None, **kwargs):
    return central_components(points, mask, **kwargs)[:, 0]


def even_subset(mask, max_points):
    return torch.from_numpy(np.stack([segment.even_subset(_np(m).astype(bool), max_points) for m in mask]))
