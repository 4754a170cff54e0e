"""Tests of graphfit.metrics: unoriented angles, RMSE and PGP on numpy arrays and torch tensors."""

import re

import numpy as np
import pytest
import torch

from graphfit.metrics import PGP_THRESHOLDS_DEG, angle_errors_deg, pgp, rmse_deg

SEED = 0
ANGLE_TOL_DEG = 1e-9
X = [1.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("pred", "expected"),
    [
        ([1.0, 0.0, 0.0], 0.0),
        ([-3.0, 0.0, 0.0], 0.0),
        ([1.0, 1.0, 0.0], 45.0),
        ([-1.0, 0.0, 1.0], 45.0),
        ([0.0, 0.0, 0.5], 90.0),
        ([1.0, np.sqrt(3.0), 0.0], 60.0),
        ([-np.sqrt(3.0), 0.0, -1.0], 30.0),
    ],
)
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_known_angles(pred, expected, backend):
    pred, gt = np.array([pred]), np.array([X])
    if backend == "torch":
        pred, gt = torch.from_numpy(pred).float(), torch.from_numpy(gt).float()
    angles = angle_errors_deg(pred, gt)
    assert isinstance(angles, torch.Tensor if backend == "torch" else np.ndarray)
    assert angles.dtype in (np.float64, torch.float64)
    assert abs(float(angles[0]) - expected) < 1e-5


def random_unit(count: int, rng: np.random.Generator) -> np.ndarray:
    vectors = rng.normal(size=(count, 3))
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def rotated_by(gt: np.ndarray, angles_deg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Vectors at the given angles from gt (rotated towards a random perpendicular direction)."""
    perpendicular = np.cross(gt, random_unit(len(gt), rng))
    perpendicular /= np.linalg.norm(perpendicular, axis=1, keepdims=True)
    theta = np.deg2rad(angles_deg)[:, None]
    return np.cos(theta) * gt + np.sin(theta) * perpendicular


def test_constructed_angles_are_recovered_also_near_zero():
    rng = np.random.default_rng(SEED)
    expected = np.concatenate([[0.0, 1e-6, 1e-3], rng.uniform(0.0, 90.0, 997)])
    gt = random_unit(len(expected), rng)
    pred = rotated_by(gt, expected, rng) * rng.uniform(0.1, 10.0, (len(expected), 1))
    flip = np.where(rng.random(len(expected)) < 0.5, -1.0, 1.0)[:, None]
    angles = angle_errors_deg(pred * flip, gt)
    assert np.abs(angles - expected).max() < ANGLE_TOL_DEG
    torch_angles = angle_errors_deg(torch.from_numpy(pred * flip), torch.from_numpy(gt))
    assert np.abs(torch_angles.numpy() - angles).max() < ANGLE_TOL_DEG


def test_batched_shapes_are_kept():
    rng = np.random.default_rng(SEED)
    gt = random_unit(8, rng)
    expected = np.linspace(0.0, 90.0, 8)
    angles = angle_errors_deg(rotated_by(gt, expected, rng).reshape(2, 4, 3), gt.reshape(2, 4, 3))
    assert np.abs(angles - expected.reshape(2, 4)).max() < ANGLE_TOL_DEG


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_rmse_and_pgp_of_constructed_case(backend):
    rng = np.random.default_rng(SEED)
    errors = np.array([0.0, 3.0, 8.0, 20.0, 60.0, 90.0, 4.0, 12.0])
    gt = random_unit(len(errors), rng)
    pred = rotated_by(gt, errors, rng)
    if backend == "torch":
        pred, gt = torch.from_numpy(pred), torch.from_numpy(gt)
    rmse = rmse_deg(pred, gt)
    assert isinstance(rmse, float)
    assert rmse == pytest.approx(np.sqrt(np.mean(errors**2)), abs=1e-9)
    assert [pgp(pred, gt, t) for t in PGP_THRESHOLDS_DEG] == [3 / 8, 4 / 8]
    assert pgp(pred, gt, 90.5) == 1.0 and pgp(pred, gt, 1e-3) == 1 / 8


def test_rmse_of_flipped_and_scaled_normals_is_zero():
    gt = random_unit(50, np.random.default_rng(SEED))
    assert rmse_deg(-2.5 * gt, gt) < ANGLE_TOL_DEG
    assert pgp(-2.5 * gt, gt, 5.0) == 1.0


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_shape_mismatch_names_both_shapes(backend):
    pred, gt = np.ones((5, 3)), np.ones((4, 3))
    if backend == "torch":
        pred, gt = torch.ones(5, 3), torch.ones(4, 3)
    message = re.escape("same shape (..., 3), got (5, 3) and (4, 3)")
    for metric in (angle_errors_deg, rmse_deg):
        with pytest.raises(ValueError, match=message):
            metric(pred, gt)
    with pytest.raises(ValueError, match=message):
        pgp(pred, gt, 5.0)


@pytest.mark.parametrize(
    ("pred", "gt", "message"),
    [
        (np.ones((4, 2)), np.ones((4, 2)), re.escape("got (4, 2) and (4, 2)")),
        (np.ones(()), np.ones(()), re.escape("got () and ()")),
        (
            np.array([X, [0.0, 0.0, 0.0]]),
            np.array([X, X]),
            re.escape(
                "angle_errors_deg: expected non-zero finite vectors in pred, got [0.0, 0.0, 0.0]"
            ),
        ),
        (
            np.array([X, X]),
            np.array([X, [0.0, 0.0, 0.0]]),
            re.escape(
                "angle_errors_deg: expected non-zero finite vectors in gt, got [0.0, 0.0, 0.0]"
            ),
        ),
        (
            np.array([X, [np.nan, 0, 1]]),
            np.array([X, X]),
            re.escape(
                "angle_errors_deg: expected non-zero finite vectors in pred, got [nan, 0.0, 1.0] "
                "(a zero-length or non-finite vector) at index (1,)"
            ),
        ),
        (
            np.array([[X, X], [X, [0.0, np.inf, 0.0]]]),
            np.array([[X, X], [X, X]]),
            re.escape("got [0.0, inf, 0.0] (a zero-length or non-finite vector) at index (1, 1)"),
        ),
    ],
)
@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_invalid_normals_are_rejected(pred, gt, message, backend):
    if backend == "torch":
        pred, gt = torch.from_numpy(pred), torch.from_numpy(gt)
    with pytest.raises(ValueError, match=message):
        angle_errors_deg(pred, gt)


def test_other_errors():
    with pytest.raises(
        TypeError, match="both be numpy arrays or both torch tensors, got Tensor and ndarray"
    ):
        angle_errors_deg(torch.ones(2, 3), np.ones((2, 3)))
    with pytest.raises(
        ValueError,
        match=re.escape(
            "rmse_deg: expected pred and gt to hold at least one normal, got shapes (0, 3) and "
            "(0, 3)"
        ),
    ):
        rmse_deg(np.ones((0, 3)), np.ones((0, 3)))
    with pytest.raises(
        ValueError,
        match=re.escape(
            "pgp: expected pred and gt to hold at least one normal, got shapes (2, 0, 3)"
        ),
    ):
        pgp(torch.ones(2, 0, 3), torch.ones(2, 0, 3), 5.0)
    with pytest.raises(ValueError, match=re.escape("rmse_deg: pred and gt must have the same")):
        rmse_deg(np.ones((2, 3)), np.ones((3, 3)))
    for threshold in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="pgp: threshold_deg must be finite and > 0"):
            pgp(np.ones((2, 3)), np.ones((2, 3)), threshold)
