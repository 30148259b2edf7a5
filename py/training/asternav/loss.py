"""The heteroscedastic depth loss of paper Eq. 5.

    L = Huber_delta(Z_pred, Z_gt) * exp(-s) + s / 2,    s = log Upsilon^2 (the log-variance)

per pixel, averaged over the valid pixels of the whole batch (pixels with a real surface;
``valid`` false marks "no return", where there is no depth to learn). The form follows
Kendall and Gal's aleatoric loss, as Ajna uses it: a pixel may buy a smaller weight on its
error by declaring a larger variance, at the price of ``s / 2``. For errors inside the
Huber threshold (``0.5 e^2``) the optimum is ``exp(s) = e^2``, so ``exp(s / 2)`` reads as a
standard deviation in metres; beyond it the penalty grows linearly, so a few badly wrong
pixels (edges, dot-free regions) cannot dominate the batch.

Masking the no-return pixels, as the paper does, leaves the network free to read empty
space as near, and a planner then dodges it. With ``no_return_depth_m`` set they are
supervised one-sidedly instead, and the mean runs over all pixels: a prediction nearer than
that depth counts as an error of ``depth - no_return_depth_m``, one at or beyond it as none,
in the same form (so their variance is learned too). ``no_return_weight`` scales each such
pixel against a surface pixel in that (weighted) mean: on frames that are mostly empty space,
the one-sided term otherwise takes much of a small network's capacity from the surfaces.

Huber_delta(e) = 0.5 e^2 for |e| <= delta, else delta (|e| - delta / 2) (torch's
``huber_loss``, in metres).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F  # noqa: N812 (the PyTorch idiom)

__all__ = ["DEFAULT_HUBER_DELTA_M", "heteroscedastic_loss"]

DEFAULT_HUBER_DELTA_M = 0.1
"""Errors above 10 cm (about a quarter of the 0.25 m plane spacing at 1 m and beyond)
count linearly."""


def heteroscedastic_loss(
    depth: torch.Tensor,
    log_variance: torch.Tensor,
    target: torch.Tensor,
    valid: torch.Tensor,
    *,
    delta_m: float = DEFAULT_HUBER_DELTA_M,
    no_return_depth_m: float = 0.0,
    no_return_weight: float = 1.0,
) -> torch.Tensor:
    """Eq. 5 averaged over the valid pixels; all tensors ``[N, 1, H, W]``.

    ``no_return_depth_m`` > 0 also averages in the no-return pixels, penalised only where
    the prediction is nearer than it (see the module doc); 0 masks them out.
    ``no_return_weight`` (> 0) is the weight of each of those pixels in the mean, against 1
    for a surface pixel.

    Computed in float32 whatever the autocast dtype, since ``exp(-s)`` of a half-precision
    ``s`` loses the small errors that matter most. With no valid pixel at all the loss is
    a zero that still carries a (zero) gradient to both outputs, so a batch of empty
    frames neither produces NaN nor breaks the backward pass.
    """
    if not (depth.shape == log_variance.shape == target.shape == valid.shape):
        raise ValueError(
            "heteroscedastic_loss: shapes differ: depth "
            f"{list(depth.shape)}, log_variance {list(log_variance.shape)}, target "
            f"{list(target.shape)}, valid {list(valid.shape)}"
        )
    if delta_m <= 0:
        raise ValueError(f"heteroscedastic_loss: delta_m must be > 0, got {delta_m}")
    if not no_return_depth_m >= 0:
        raise ValueError(
            f"heteroscedastic_loss: no_return_depth_m must be >= 0, got {no_return_depth_m}"
        )
    if not no_return_weight > 0:
        raise ValueError(
            f"heteroscedastic_loss: no_return_weight must be > 0, got {no_return_weight}"
        )
    depth, log_variance, target = depth.float(), log_variance.float(), target.float()
    surface = valid.to(torch.bool)
    error = torch.where(surface, depth - target, torch.clamp(depth - no_return_depth_m, max=0.0))
    empty_weight = no_return_weight if no_return_depth_m > 0 else 0.0
    weight = torch.where(surface, 1.0, empty_weight).to(depth.dtype)
    huber = F.huber_loss(error, torch.zeros_like(error), reduction="none", delta=delta_m)
    per_pixel = huber * torch.exp(-log_variance) + 0.5 * log_variance
    # where() rather than multiplying by the weight: masked pixels may hold inf or
    # NaN-producing values (a huge log-variance), and 0 * inf would poison the sum.
    total = torch.where(weight > 0, per_pixel * weight, torch.zeros_like(per_pixel)).sum()
    return total / weight.sum().clamp(min=torch.finfo(total.dtype).tiny)
