"""Training losses, as modules the LightningModules hold (cf. lightning-hydra-template's ``criterion``)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["VolumeLoss"]


class VolumeLoss(nn.Module):
    """L1 on log-volume (≈ relative error) per labelled crop, weighted by the label's confidence, plus
    ``semiaxes_weight`` × L1 on log semi-axes where known, plus ``aux_weight`` × L1 on a model's auxiliary
    log-volume (the hybrid's regression fallback) when it has one, plus ``scale_weight`` × the Laplace negative
    log-likelihood ``|e| / b + log b`` of a heteroscedastic head's scale ``b`` (``log_volume_scale``) for the
    log-volume error ``e``. The error is detached in that term: the scale learns how far off the volume is
    without pulling the volume towards crops it calls easy (the L1 term alone trains the volume, as without
    the head; cf. the "β-NLL" remedy of Seitzer et al., ICLR 2022, taken to its end).

    Args:
        semiaxes_weight, aux_weight, scale_weight: the weights of the three extra terms (0 turns one off).

    Inputs of ``forward``: the model's output dict (``log_volume (B,)`` of cm³, optional ``log_semiaxes (B, 3)``
    of cm and ``aux_log_volume (B,)``) and the batch (``volume (B,)`` m³, NaN or ≤ 0 when unlabelled;
    ``semiaxes (B, 3)`` m, NaN when unknown; optional ``weight (B,)``). Returns the scalar loss.
    """

    def __init__(self, semiaxes_weight: float = 0.1, aux_weight: float = 0.5, scale_weight: float = 0.1):
        super().__init__()
        self.semiaxes_weight, self.aux_weight = float(semiaxes_weight), float(aux_weight)
        self.scale_weight = float(scale_weight)

    def forward(self, out: dict[str, Tensor], batch: dict[str, Tensor]) -> Tensor:
        # per-crop label weights: 1 for ground truth, the teacher's confidence for pseudo-labels, 0 without a label
        labelled = torch.isfinite(batch["volume"]) & (batch["volume"] > 0)
        weight = torch.where(labelled, batch.get("weight", torch.ones_like(batch["volume"])), 0.0)
        target = torch.log(torch.where(labelled, batch["volume"], 1.0) * 1e6)
        total = weight.sum().clamp_min(1e-6)
        error = (out["log_volume"] - target).abs()
        loss = (weight * error).sum() / total
        if "log_volume_scale" in out and self.scale_weight > 0:
            log_scale = out["log_volume_scale"]
            nll = error.detach() * torch.exp(-log_scale) + log_scale
            loss = loss + self.scale_weight * (weight * nll).sum() / total
        if "aux_log_volume" in out and self.aux_weight > 0:
            aux = (weight * (out["aux_log_volume"] - target).abs()).sum() / total
            loss = loss + self.aux_weight * aux
        if self.semiaxes_weight > 0 and "log_semiaxes" in out:
            known = torch.isfinite(batch["semiaxes"]).all(-1) & (weight > 0)
            if bool(known.any()):
                target = torch.log(batch["semiaxes"][known] * 100)
                per_crop = (out["log_semiaxes"][known] - target).abs().mean(-1)
                loss = loss + self.semiaxes_weight * (weight[known] * per_crop).sum() / weight[known].sum()
        return loss
