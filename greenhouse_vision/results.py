"""What `greenhouse_vision.api`'s models return: one `VolumeResult` or `MildewResult` per item, and the
calibrated intervals (widened outside a calibration's domain) and reference-ball fits that fill them (numpy only).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from greenhouse_vision.inputs import _Item

__all__ = ["MildewResult", "VolumeResult"]


@dataclass
class VolumeResult:
    """One crop's estimate: ``volume_cm3`` and, where the model gives them, ``semiaxes_mm`` (descending);
    ``found=False`` with a ``reason`` when there is none; ``warnings`` (e.g. units) that did not stop it; with a
    calibration, an error bar (``volume_std_cm3``, ``lower_cm3``–``upper_cm3``: 90 %) and ``flagged``."""

    source: str
    found: bool
    volume_cm3: float | None = None
    semiaxes_mm: list[float] | None = None
    num_points: int = 0
    reason: str | None = None
    warnings: list[str] = field(default_factory=list)
    # with a calibration (``load(..., calibration=FILE)``): the calibrated (bias-corrected) volume, its std, the
    # 90 % interval for the true volume, and whether that interval is wider than ``flag_width`` × the volume
    calibrated_cm3: float | None = None
    volume_std_cm3: float | None = None
    lower_cm3: float | None = None
    upper_cm3: float | None = None
    flagged: bool | None = None
    # a reference ball (a crop with ``reference_diameter``): fit as a sphere whatever the model; its known and
    # fitted diameters and their ratio, the capture's depth scale (`models.fitter.sphere`)
    reference_diameter_mm: float | None = None
    fitted_diameter_mm: float | None = None
    reference_scale: float | None = None
    # with a calibration that records its crops' domain: why this crop lies outside it (its interval is widened)
    outside: str | None = None

    def to_dict(self) -> dict:
        row = asdict(self)
        row["semiaxes_mm"] = None if self.semiaxes_mm is None else " ".join(f"{a:.2f}" for a in self.semiaxes_mm)
        row["warnings"] = "; ".join(self.warnings)
        return row


@dataclass
class MildewResult:
    """One image (or one tile of a frame: ``frame`` and its ``box`` x0, y0, x1, y1 in pixels): ``p_mildew`` and the
    class at the model's validation-chosen ``threshold``; ``resize`` says how it became the network's square."""

    source: str
    p_mildew: float | None
    mildew: bool | None
    label: str | None
    threshold: float
    reason: str | None = None
    frame: str | None = None
    box: list[int] | None = None
    resize: str | None = None

    def to_dict(self) -> dict:
        row = asdict(self)
        row["box"] = None if self.box is None else " ".join(map(str, self.box))
        return row


@dataclass
class _Volumes:
    """What a model's ``_volumes`` gives: ``volume (B,)`` m³, ``semiaxes (B, 3)`` m (or None), ``found (B,)``,
    ``reasons`` (why nothing was found, or None), ``features`` (each crop's own uncertainty features beyond
    `crop_features`' defaults, or None) and, for the ensemble, its finished ``intervals``."""

    volume: np.ndarray
    semiaxes: np.ndarray | None
    found: np.ndarray
    reasons: list | None = None
    features: list[dict] | None = None
    intervals: list | None = None


def _domain_table(crops) -> dict[str, np.ndarray]:
    """The crops' `greenhouse_vision.domain.crop_domain`, name → ``(B,)``."""
    from greenhouse_vision.domain import crop_domain
    from greenhouse_vision.uncertainty import feature_table

    return feature_table([crop_domain(crop) for crop in crops])


def _calibrated(calibration, out: _Volumes, crops, domain=None) -> dict[str, np.ndarray]:
    """``calibration`` on ``out``: `uncertainty.intervals` (m³, NaN where nothing was found), widened outside its
    domain, with ``outside``: each crop's reasons."""
    from greenhouse_vision.uncertainty import crop_features, feature_table, intervals

    rows = out.features or [crop_features(crop, float(v)) for crop, v in zip(crops, out.volume)]
    table = feature_table(rows)
    if not np.asarray(out.found).any():  # no crop got a fit, so none has a fit's features: no interval for any
        table |= {name: np.full(len(rows), np.nan) for name in calibration.missing(table)}
    if domain is None and calibration.domain:
        domain = _domain_table(crops)
    return intervals(calibration, np.where(out.found, out.volume, np.nan), table, domain)


def _interval_dicts(bounds: dict[str, np.ndarray], volume, flag_width: float) -> list[dict | None]:
    """`uncertainty.intervals`' arrays → per crop the `VolumeResult` fields in cm³ (None without an interval)."""
    out = []
    outside = bounds.get("outside") or [[]] * len(volume)
    for i, v in enumerate(volume):
        if not (np.isfinite(bounds["calibrated"][i]) and np.isfinite(bounds["std"][i])):
            out.append(None)
            continue
        cm3 = {key: float(bounds[key][i]) * 1e6 for key in ("calibrated", "std", "lower", "upper")}
        out.append(
            {
                "calibrated_cm3": cm3["calibrated"],
                "volume_std_cm3": cm3["std"],
                "lower_cm3": cm3["lower"],
                "upper_cm3": cm3["upper"],
                "flagged": bool(cm3["upper"] - cm3["lower"] > flag_width * float(v) * 1e6),
                "outside": "; ".join(outside[i]) or None,
            }
        )
    return out


def _reference_result(item: _Item, points: np.ndarray, notes: list[str]) -> VolumeResult:
    """A reference ball's result: its sphere fit (`models.fitter.sphere.fit_sphere`), whatever the model."""
    from greenhouse_vision.models.fitter.sphere import fit_sphere

    fit = fit_sphere(points, item.reference_diameter)
    known = item.reference_diameter * 1000.0
    if not fit.found:
        reason = f"reference ball ({known:.0f} mm): {fit.reason}"
        return VolumeResult(item.source, False, num_points=len(points), reason=reason, warnings=notes,
                            reference_diameter_mm=known)  # fmt: skip
    return VolumeResult(
        item.source,
        True,
        4.0 / 3.0 * np.pi * fit.radius**3 * 1e6,
        [fit.radius * 1e3] * 3,
        len(points),
        warnings=notes,
        reference_diameter_mm=known,
        fitted_diameter_mm=fit.diameter_mm,
        reference_scale=fit.scale,
    )
