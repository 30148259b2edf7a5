"""Eq. 5 against values computed by hand."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from asternav.loss import heteroscedastic_loss  # noqa: E402


def tensor(values: list[float]) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float32).reshape(1, 1, 1, len(values))


def test_loss_matches_hand_computed_values() -> None:
    # delta = 0.1 m. Pixel 1: e = 0.05 (quadratic: 0.5 * 0.05^2 = 0.00125), s = 0.
    # Pixel 2: e = -0.3 (linear: 0.1 * (0.3 - 0.05) = 0.025), s = ln 0.01.
    # Pixel 3 is not valid and must not count, whatever its values.
    depth = tensor([1.05, 0.7, 9.0])
    target = tensor([1.0, 1.0, 0.0])
    log_variance = tensor([0.0, math.log(0.01), -50.0])
    valid = tensor([1, 1, 0]).bool()
    first = 0.00125 * 1.0 + 0.0
    second = 0.025 * 100.0 + 0.5 * math.log(0.01)
    expected = (first + second) / 2
    loss = heteroscedastic_loss(depth, log_variance, target, valid, delta_m=0.1)
    assert loss.item() == pytest.approx(expected, rel=1e-5)


def test_loss_gradient_matches_eq5() -> None:
    # d/dZ of Huber * exp(-s) in the quadratic range is e * exp(-s); d/ds is
    # -Huber * exp(-s) + 1/2. One valid pixel, so the mean divides by 1.
    depth = tensor([2.02]).requires_grad_()
    log_variance = tensor([math.log(1e-3)]).requires_grad_()
    loss = heteroscedastic_loss(depth, log_variance, tensor([2.0]), tensor([1]).bool(), delta_m=0.1)
    loss.backward()
    e = 0.02
    assert depth.grad is not None
    assert log_variance.grad is not None
    assert depth.grad.item() == pytest.approx(e / 1e-3, rel=1e-4)
    assert log_variance.grad.item() == pytest.approx(-0.5 * e * e / 1e-3 + 0.5, rel=1e-4)


def test_no_valid_pixel_gives_zero_with_gradient() -> None:
    depth = tensor([1.0, 2.0]).requires_grad_()
    log_variance = tensor([0.0, 1.0]).requires_grad_()
    loss = heteroscedastic_loss(depth, log_variance, tensor([0.0, 0.0]), tensor([0, 0]).bool())
    assert loss.item() == 0.0
    loss.backward()
    assert depth.grad is not None
    assert log_variance.grad is not None
    assert torch.equal(depth.grad, torch.zeros_like(depth))
    assert torch.equal(log_variance.grad, torch.zeros_like(log_variance))


def test_loss_is_mean_over_valid_pixels_of_the_whole_batch() -> None:
    depth = torch.full((2, 1, 2, 2), 1.0)
    target = torch.full((2, 1, 2, 2), 1.2)  # e = 0.2: linear range, Huber = 0.015
    log_variance = torch.zeros((2, 1, 2, 2))
    valid = torch.zeros((2, 1, 2, 2), dtype=torch.bool)
    valid[0, 0, 0, 0] = True
    valid[1] = True
    loss = heteroscedastic_loss(depth, log_variance, target, valid, delta_m=0.1)
    assert loss.item() == pytest.approx(0.1 * (0.2 - 0.05), rel=1e-5)


def test_no_return_pixels_are_held_beyond_a_depth_one_sidedly() -> None:
    # Pixel 1: a surface, e = -0.2 (linear: 0.1 * (0.2 - 0.05) = 0.015), s = 0.
    # Pixel 2: no return read at 2.0 m, 0.5 m nearer than 2.5 m: 0.1 * (0.5 - 0.05) = 0.045,
    # at s = ln 0.25 weighted 4 and charged 0.5 ln 0.25.
    # Pixel 3: no return read at 2.7 m, beyond 2.5 m: no error, only 0.5 s = 0.5 ln 0.5.
    depth = tensor([1.0, 2.0, 2.7]).requires_grad_()
    log_variance = tensor([0.0, math.log(0.25), math.log(0.5)])
    target = tensor([1.2, 0.0, 0.0])
    valid = tensor([1, 0, 0]).bool()
    expected = (0.015 + (0.045 * 4 + 0.5 * math.log(0.25)) + 0.5 * math.log(0.5)) / 3
    loss = heteroscedastic_loss(
        depth, log_variance, target, valid, delta_m=0.1, no_return_depth_m=2.5
    )
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    assert depth.grad is not None
    # Linear Huber: the gradient is delta * sign(e) * exp(-s) / 3 pixels; none beyond 2.5 m.
    assert depth.grad.flatten().tolist() == pytest.approx([-0.1 / 3, -0.4 / 3, 0.0], rel=1e-5)
    masked = heteroscedastic_loss(depth, log_variance, target, valid, delta_m=0.1)
    assert masked.item() == pytest.approx(0.015, rel=1e-5)
    # Weighted 0.25 each, the two no-return pixels count as half a surface pixel together.
    weighted = heteroscedastic_loss(
        depth, log_variance, target, valid, no_return_depth_m=2.5, no_return_weight=0.25
    )
    expected_weighted = (
        0.015 + 0.25 * (0.045 * 4 + 0.5 * math.log(0.25)) + 0.25 * 0.5 * math.log(0.5)
    ) / 1.5
    assert weighted.item() == pytest.approx(expected_weighted, rel=1e-5)
    # A weight with the supervision off changes nothing: the pixels stay masked.
    off = heteroscedastic_loss(depth, log_variance, target, valid, no_return_weight=0.25)
    assert off.item() == pytest.approx(0.015, rel=1e-5)


def test_bad_arguments_are_errors() -> None:
    a = torch.zeros(1, 1, 2, 2)
    with pytest.raises(ValueError, match="shapes differ"):
        heteroscedastic_loss(a, a, a, torch.zeros(1, 1, 2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="delta_m"):
        heteroscedastic_loss(a, a, a, a.bool(), delta_m=0.0)
    with pytest.raises(ValueError, match="no_return_depth_m"):
        heteroscedastic_loss(a, a, a, a.bool(), no_return_depth_m=-1.0)
    with pytest.raises(ValueError, match="no_return_weight"):
        heteroscedastic_loss(a, a, a, a.bool(), no_return_depth_m=2.5, no_return_weight=0.0)
