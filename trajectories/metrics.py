"""Displacement metrics (DESIGN.md section 2), NaN-aware for padded futures.

All functions take predictions ``pred [B, K, T, 2]`` (K samples) and the ground truth
``truth [B, T, 2]`` (NaN at missing steps) and return one value per scene, ``[B]``. Missing
future steps are left out of every mean; a scene without any observed future step gets NaN.

* ``ade``: mean over samples k and observed steps t of ||pred[k, t] - truth[t]|| (the seed
  paper's metric: the mean over samples, not the best sample).
* ``min_ade``: min over samples of the mean over observed steps (minADE_K).
* ``fde``: mean over samples of the error at the last observed future step.
* ``min_fde``: min over samples of that error.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["ade", "displacement", "fde", "min_ade", "min_fde"]


def _check(pred: Tensor, truth: Tensor) -> None:
    if pred.dim() != 4 or pred.shape[-1] != 2:
        raise ValueError(f"metrics: expected pred [B, K, T, 2], got {tuple(pred.shape)}")
    if truth.dim() != 3 or truth.shape[-1] != 2:
        raise ValueError(f"metrics: expected truth [B, T, 2], got {tuple(truth.shape)}")
    if pred.shape[0] != truth.shape[0] or pred.shape[2] != truth.shape[1]:
        raise ValueError(
            f"metrics: pred {tuple(pred.shape)} and truth {tuple(truth.shape)} disagree on B or T"
        )


def displacement(pred: Tensor, truth: Tensor) -> tuple[Tensor, Tensor]:
    """Per-step errors [B, K, T] (0 where missing) and the mask [B, T] of observed steps."""
    _check(pred, truth)
    mask = torch.isfinite(truth).all(dim=-1)
    safe = torch.where(mask[..., None], truth, torch.zeros_like(truth))
    err = torch.linalg.vector_norm(pred - safe[:, None], dim=-1)
    err = torch.where(mask[:, None], err, torch.zeros_like(err))
    return err, mask


def _per_sample_ade(pred: Tensor, truth: Tensor) -> Tensor:
    err, mask = displacement(pred, truth)
    count = mask.sum(dim=-1).to(err.dtype)  # [B]
    out = err.sum(dim=-1) / count[:, None]
    return torch.where(count[:, None] > 0, out, torch.full_like(out, float("nan")))


def ade(pred: Tensor, truth: Tensor) -> Tensor:
    """Average displacement error, mean over samples and observed steps, [B]."""
    return _per_sample_ade(pred, truth).mean(dim=1)


def min_ade(pred: Tensor, truth: Tensor) -> Tensor:
    """minADE_K: the best sample's average displacement error, [B]."""
    return _per_sample_ade(pred, truth).min(dim=1).values


def _per_sample_fde(pred: Tensor, truth: Tensor) -> Tensor:
    err, mask = displacement(pred, truth)
    T = mask.shape[-1]
    steps = torch.arange(T, device=mask.device).expand_as(mask)
    last = torch.where(mask, steps, torch.full_like(steps, -1)).max(dim=-1).values  # [B]
    idx = last.clamp(min=0)[:, None, None].expand(-1, err.shape[1], 1)
    out = err.gather(-1, idx)[..., 0]
    return torch.where(last[:, None] >= 0, out, torch.full_like(out, float("nan")))


def fde(pred: Tensor, truth: Tensor) -> Tensor:
    """Final displacement error at the last observed step, mean over samples, [B]."""
    return _per_sample_fde(pred, truth).mean(dim=1)


def min_fde(pred: Tensor, truth: Tensor) -> Tensor:
    """Final displacement error of the best sample, [B]."""
    return _per_sample_fde(pred, truth).min(dim=1).values
