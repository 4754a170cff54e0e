"""graphfit.losses: every term on cases whose value is known by hand, and the combined loss."""

import math

import pytest
import torch

from graphfit.losses import (
    LossConfig,
    consistency_loss,
    graphfit_loss,
    orthogonality_loss,
    sine_loss,
)
from graphfit.nn import GraphFitOutput
from graphfit.nn.layers import quaternion_to_rotation

X_AXIS = torch.tensor([1.0, 0.0, 0.0])
Z_AXIS = torch.tensor([0.0, 0.0, 1.0])


def test_sine_perpendicular_parallel_flipped():
    pred = torch.stack([X_AXIS, Z_AXIS, -Z_AXIS])
    gt = Z_AXIS.expand(3, 3)
    torch.testing.assert_close(sine_loss(pred, gt), torch.tensor([1.0, 0.0, 0.0]))


def test_sine_known_angle_and_scale_invariance():
    angle = math.radians(30)
    pred = torch.tensor([[math.sin(angle), 0.0, math.cos(angle)]])
    torch.testing.assert_close(sine_loss(pred, Z_AXIS[None]), torch.tensor([0.5]))
    # Non-unit inputs are normalised: only the angle matters.
    torch.testing.assert_close(sine_loss(7 * pred, 0.1 * Z_AXIS[None]), torch.tensor([0.5]))


def test_sine_keeps_leading_dims(generator):
    pred = torch.randn(2, 5, 3, generator=generator)
    gt = torch.randn(2, 5, 3, generator=generator)
    cosine = torch.nn.functional.cosine_similarity(pred, gt, dim=-1)
    torch.testing.assert_close(sine_loss(pred, gt), (1 - cosine**2).sqrt())


def test_orthogonality_zero_for_rotations(generator):
    rotations = quaternion_to_rotation(torch.randn(16, 4, generator=generator, dtype=torch.float64))
    torch.testing.assert_close(
        orthogonality_loss(rotations), torch.zeros(16, dtype=torch.float64), rtol=0, atol=1e-12
    )


def test_orthogonality_known_values():
    # 2I: I - 4I = -3I, Frobenius norm 3 sqrt(3).
    scaled = 2 * torch.eye(3)[None]
    torch.testing.assert_close(orthogonality_loss(scaled), torch.tensor([3 * math.sqrt(3)]))
    # A shear: A A^T = [[2, 1], [1, 1]], I - A A^T = [[-1, -1], [-1, 0]], norm sqrt(3). The
    # element-wise product of the reference code (A * A^T = I) would call it orthogonal.
    shear = torch.tensor([[[1.0, 1.0], [0.0, 1.0]]])
    torch.testing.assert_close(orthogonality_loss(shear), torch.tensor([math.sqrt(3)]))


def test_consistency_constant_weights():
    """w = 0.5 everywhere, half the normals right (sine 0), half perpendicular (sine 1):
    -0.05 log 0.5 + 0.25 * 0.5 * 0.5."""
    points = 8
    weights = torch.full((1, points), 0.5)
    gt = Z_AXIS.expand(1, points, 3)
    fitted = torch.cat([Z_AXIS.expand(1, points // 2, 3), X_AXIS.expand(1, points // 2, 3)], 1)
    expected = -0.05 * math.log(0.5) + 0.25 * 0.5 * 0.5
    torch.testing.assert_close(
        consistency_loss(weights, fitted, gt, 0.05, 0.25), torch.tensor([expected])
    )


def test_consistency_is_per_patch_mean():
    weights = torch.tensor([[1.0, 1.0], [math.e, math.e]])
    normals = Z_AXIS.expand(2, 2, 3)
    # Right normals: only -lambda1 log w remains, 0 for w = 1 and -lambda1 for w = e.
    torch.testing.assert_close(
        consistency_loss(weights, normals, normals, 0.1, 0.25), torch.tensor([0.0, -0.1])
    )


def _output(normal, weights, neighbor_normals, input_transform, feature_transform):
    batch, points = weights.shape
    return GraphFitOutput(
        normal=normal,
        weights=weights,
        offsets=torch.zeros(batch, points, 3),
        neighbor_normals=neighbor_normals,
        beta=torch.zeros(batch, 10),
        fitted_order=torch.full((batch,), 3),
        input_transform=input_transform,
        feature_transform=feature_transform,
    )


def test_graphfit_loss_combines_terms_with_paper_weights():
    batch, points = 2, 4
    gt_neighbors = Z_AXIS.expand(batch, points, 3)
    output = _output(
        normal=torch.stack([X_AXIS, Z_AXIS]),  # sine 1 and 0: mean 0.5
        weights=torch.full((batch, points), math.e),  # consistency -0.05 (right normals)
        neighbor_normals=gt_neighbors,
        input_transform=torch.eye(3).expand(batch, 3, 3),  # orthogonal: 0
        feature_transform=2 * torch.eye(2).expand(batch, 2, 2),  # |I - 4I| = 3 sqrt(2)
    )
    total, terms = graphfit_loss(output, Z_AXIS.expand(batch, 3), gt_neighbors, LossConfig())
    expected = {
        "normal": 0.5,
        "consistency": -0.05,
        "input_transform": 0.0,
        "feature_transform": 0.01 * 3 * math.sqrt(2),
    }
    assert set(terms) == set(expected)
    for name, value in expected.items():
        torch.testing.assert_close(terms[name], torch.tensor(value), msg=name)
    torch.testing.assert_close(total, torch.tensor(sum(expected.values())))


def test_graphfit_loss_without_transforms_and_gradients():
    batch, points = 3, 5
    normal = torch.nn.functional.normalize(torch.randn(batch, 3), dim=-1).requires_grad_()
    output = _output(normal, torch.ones(batch, points), Z_AXIS.expand(batch, points, 3), None, None)
    total, terms = graphfit_loss(
        output, Z_AXIS.expand(batch, 3), output.neighbor_normals, LossConfig()
    )
    assert terms["input_transform"].item() == 0.0
    assert terms["feature_transform"].item() == 0.0
    torch.testing.assert_close(total, sine_loss(normal, Z_AXIS.expand(batch, 3)).mean())
    total.backward()
    assert torch.isfinite(normal.grad).all() and normal.grad.abs().sum() > 0


def test_loss_config_round_trip_and_errors():
    config = LossConfig(lambda_consistency=0.5)
    assert LossConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match=r"expected a finite lambda_log_weight >= 0, got .*=-0.1"):
        LossConfig(lambda_log_weight=-0.1)
    with pytest.raises(ValueError, match="expected a finite lambda_consistency"):
        LossConfig(lambda_consistency=math.inf)
    with pytest.raises(TypeError, match="expected lambda_input_transform to be a number"):
        LossConfig(lambda_input_transform="0.1")
    with pytest.raises(ValueError, match=r"unknown keys \['lambda5'\]"):
        LossConfig.from_dict({"lambda5": 1.0})
