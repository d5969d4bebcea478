"""Losses on the network's logits ``z`` and a target ``t`` in {0, 1}, both ``(N, 1, H, W)``.

``mse``
    Mean squared error of ``sigmoid(z)`` and ``t`` (the paper's loss).
``bce``
    Class-balanced binary cross-entropy (Xie & Tu, HED 2015): edge pixels weighted by the
    fraction of non-edge pixels in the batch and vice versa, so the rare edge class counts as
    much as the background. Normalised by the pixel count.
``dice``
    Soft Dice loss ``1 - (2 sum(p t) + 1) / (sum(p) + sum(t) + 1)`` over the batch.
``bce+dice``
    The sum of the two.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

__all__ = ["LOSSES", "get_loss"]


def mse(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return F.mse_loss(torch.sigmoid(z), t)


def balanced_bce(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    pos = t.sum()
    neg = t.numel() - pos
    beta = neg / t.numel()
    w = torch.where(t > 0.5, beta, 1.0 - beta)
    # Scaled by 2 so a balanced batch (beta = 1/2) gives plain BCE.
    return 2.0 * F.binary_cross_entropy_with_logits(z, t, weight=w)


def dice(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(z)
    return 1.0 - (2.0 * (p * t).sum() + 1.0) / (p.sum() + t.sum() + 1.0)


def bce_dice(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return balanced_bce(z, t) + dice(z, t)


LOSSES: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "mse": mse,
    "bce": balanced_bce,
    "dice": dice,
    "bce+dice": bce_dice,
}


def get_loss(name: str) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    try:
        return LOSSES[name]
    except KeyError:
        raise ValueError(f"`loss` must be one of {sorted(LOSSES)}, got {name!r}") from None
