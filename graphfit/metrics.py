"""Normal-estimation metrics of the PCPNet benchmark: unoriented angle error, RMSE and PGP.

Every function takes predicted and ground-truth normals as numpy arrays or torch tensors (both
of the same kind) of the same shape ``(..., 3)``. Vectors need not be unit length; they are
normalised, and a zero or non-finite vector is an error. Normals are unoriented: ``n`` and ``-n``
are the same normal, so errors lie in [0, 90] degrees.

Example:
    >>> import numpy as np
    >>> rmse_deg(np.array([[0.0, 0.0, 2.0]]), np.array([[0.0, 0.0, -1.0]]))
    0.0
"""

from typing import TypeVar

import numpy as np
import torch

__all__ = ["PGP_THRESHOLDS_DEG", "angle_errors_deg", "pgp", "rmse_deg"]

#: The thresholds (degrees) of the PGP columns of the paper's tables.
PGP_THRESHOLDS_DEG: tuple[float, ...] = (5.0, 10.0)

_NORMAL_DIM = 3

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


def _check_pair(pred: ArrayT, gt: ArrayT, owner: str) -> None:
    if isinstance(pred, torch.Tensor) != isinstance(gt, torch.Tensor):
        raise TypeError(
            f"{owner}: pred and gt must both be numpy arrays or both torch tensors, got "
            f"{type(pred).__name__} and {type(gt).__name__}"
        )
    pred_shape, gt_shape = tuple(pred.shape), tuple(gt.shape)
    if pred_shape != gt_shape or not pred_shape or pred_shape[-1] != _NORMAL_DIM:
        raise ValueError(
            f"{owner}: pred and gt must have the same shape (..., 3), got {pred_shape} and "
            f"{gt_shape}"
        )


def _check_vectors(vectors: ArrayT, norms: np.ndarray, label: str, owner: str) -> None:
    """Raise ValueError naming the first zero-length or non-finite of the (..., 3) ``vectors``,
    given their (...) ``norms``."""
    bad = ~np.isfinite(norms) | (norms == 0)
    if bad.any():
        first = tuple(np.argwhere(bad)[0].tolist())
        raise ValueError(
            f"{owner}: expected non-zero finite vectors in {label}, got {vectors[first].tolist()} "
            f"(a zero-length or non-finite vector) at index {first}"
        )


def _angles_numpy(pred: np.ndarray, gt: np.ndarray, owner: str) -> np.ndarray:
    pred, gt = pred.astype(np.float64), gt.astype(np.float64)
    pred_norm, gt_norm = np.linalg.norm(pred, axis=-1), np.linalg.norm(gt, axis=-1)
    _check_vectors(pred, pred_norm, "pred", owner)
    _check_vectors(gt, gt_norm, "gt", owner)
    pred, gt = pred / pred_norm[..., None], gt / gt_norm[..., None]
    sine = np.linalg.norm(np.cross(pred, gt), axis=-1)
    cosine = np.abs(np.sum(pred * gt, axis=-1))
    return np.rad2deg(np.arctan2(sine, cosine))


def _angles_torch(pred: torch.Tensor, gt: torch.Tensor, owner: str) -> torch.Tensor:
    pred, gt = pred.detach().to(torch.float64), gt.detach().to(torch.float64)
    pred_norm = torch.linalg.vector_norm(pred, dim=-1)
    gt_norm = torch.linalg.vector_norm(gt, dim=-1)
    _check_vectors(pred, pred_norm.cpu().numpy(), "pred", owner)
    _check_vectors(gt, gt_norm.cpu().numpy(), "gt", owner)
    pred, gt = pred / pred_norm[..., None], gt / gt_norm[..., None]
    sine = torch.linalg.vector_norm(torch.linalg.cross(pred, gt, dim=-1), dim=-1)
    cosine = (pred * gt).sum(dim=-1).abs()
    return torch.rad2deg(torch.atan2(sine, cosine))


def angle_errors_deg(pred: ArrayT, gt: ArrayT) -> ArrayT:
    """Unoriented angle between predicted and ground-truth normals, in degrees.

    The angle is ``arccos(|cos|)`` of the normalised vectors, evaluated as
    ``atan2(|p x g|, |p . g|)``: the same value, but accurate near 0 degrees where ``arccos``
    of a clamped cosine loses half the digits; no clamping is needed.

    Args:
        pred: (..., 3) predicted normals (numpy array or torch tensor), any non-zero length.
        gt: (..., 3) ground-truth normals, the same kind and shape as ``pred``.

    Returns:
        (...) float64 angles in [0, 90]: a numpy array, or a tensor (detached, on the device
        of ``pred``) for tensor inputs.

    Raises:
        TypeError: one input is a tensor and the other is not.
        ValueError: shapes differ or are not (..., 3), or a vector is zero or non-finite.
    """
    return _angle_errors(pred, gt, "angle_errors_deg")


def _angle_errors(pred: ArrayT, gt: ArrayT, owner: str) -> ArrayT:
    """:func:`angle_errors_deg`, its errors starting with ``owner``."""
    if not isinstance(pred, torch.Tensor):
        pred, gt = np.asarray(pred), np.asarray(gt)
    _check_pair(pred, gt, owner)
    if isinstance(pred, torch.Tensor):
        return _angles_torch(pred, gt, owner)
    return _angles_numpy(pred, gt, owner)


def _nonempty_angles(pred: ArrayT, gt: ArrayT, owner: str) -> np.ndarray:
    angles = _angle_errors(pred, gt, owner)
    if isinstance(angles, torch.Tensor):
        angles = angles.cpu().numpy()
    if angles.size == 0:
        raise ValueError(
            f"{owner}: expected pred and gt to hold at least one normal, got shapes "
            f"{tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    return angles


def rmse_deg(pred: ArrayT, gt: ArrayT) -> float:
    """Root mean square of the unoriented angle errors, in degrees (PCPNet's per-shape metric).

    Args:
        pred: (..., 3) predicted normals, as for :func:`angle_errors_deg`.
        gt: (..., 3) ground-truth normals.

    Returns:
        ``sqrt(mean(angle_errors_deg(pred, gt) ** 2))`` over all normals, in [0, 90].

    Raises:
        TypeError, ValueError: as for :func:`angle_errors_deg`; ValueError also for no normals.
    """
    angles = _nonempty_angles(pred, gt, "rmse_deg")
    return float(np.sqrt(np.mean(np.square(angles))))


def pgp(pred: ArrayT, gt: ArrayT, threshold_deg: float) -> float:
    """Percentage of good points: the share of normals whose angle error is below a threshold.

    Args:
        pred: (..., 3) predicted normals, as for :func:`angle_errors_deg`.
        gt: (..., 3) ground-truth normals.
        threshold_deg: the threshold in degrees, finite and > 0 (the paper uses 5 and 10, see
            :data:`PGP_THRESHOLDS_DEG`). An error equal to it does not count as good.

    Returns:
        the share of normals with ``angle < threshold_deg``, in [0, 1].

    Raises:
        TypeError, ValueError: as for :func:`angle_errors_deg`; ValueError also for no normals
            or a ``threshold_deg`` that is not finite and > 0.
    """
    if not 0.0 < threshold_deg < float("inf"):
        raise ValueError(f"pgp: threshold_deg must be finite and > 0, got {threshold_deg}")
    angles = _nonempty_angles(pred, gt, "pgp")
    return float(np.mean(angles < threshold_deg))
