"""The GraphFit training loss (paper, section 3 and appendix), as pure functions.

All normals must be in one frame. :class:`graphfit.nn.GraphFitOutput` gives every normal in the
input patch frame (the jet's normals rotated back by A1^T), so the ground truth is simply the
patch's normals in that same frame: the query normal and the point normals rotated into the
patch's PCA frame by the rotation that made the patch (``graphfit.ops.extract_patches``).
"""

import dataclasses
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from graphfit.nn.config import SerializableConfig
from graphfit.nn.model import GraphFitOutput
from graphfit.validation import check_float

__all__ = [
    "LossConfig",
    "consistency_loss",
    "graphfit_loss",
    "orthogonality_loss",
    "sine_loss",
]


@dataclass(frozen=True)
class LossConfig(SerializableConfig):
    """Weights of the GraphFit training loss (paper, appendix; see :func:`graphfit_loss`).

    ``total = sin(n_gt, n) + consistency(lambda_log_weight, lambda_consistency)
    + lambda_input_transform * |I - A1 A1^T| + lambda_feature_transform * |I - A2 A2^T|``.

    Attributes:
        lambda_log_weight: lambda1, weight of the -mean log(w) term (keeps weights from
            collapsing to the floor). Default 0.05.
        lambda_consistency: lambda2, weight of mean w_j |n_gt,j x n_j|. Default 0.25.
        lambda_input_transform: lambda3, weight of the orthogonality of A1. Default 0.1.
        lambda_feature_transform: lambda4, weight of the orthogonality of A2. Default 0.01.

    Raises:
        TypeError, ValueError: for a weight that is not a finite number >= 0, naming it.
    """

    lambda_log_weight: float = 0.05
    lambda_consistency: float = 0.25
    lambda_input_transform: float = 0.1
    lambda_feature_transform: float = 0.01

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            check_float(type(self).__name__, field.name, getattr(self, field.name), positive=False)


def sine_loss(pred: Tensor, gt: Tensor) -> Tensor:
    """Sine of the angle between two unoriented normals: ``|n_gt x n|`` for unit vectors.

    Args:
        pred: (..., 3) predicted normals, non-zero.
        gt: (..., 3) reference normals, same shape, non-zero.

    Returns:
        (...) values in [0, 1]: 0 for parallel or opposite normals (flip-invariant), 1 for
        perpendicular ones. Both inputs are normalised first, so the value is the sine even for
        vectors that are not exactly unit.
    """
    return torch.linalg.cross(F.normalize(gt, dim=-1), F.normalize(pred, dim=-1)).norm(dim=-1)


def consistency_loss(
    weights: Tensor,
    neighbor_normals: Tensor,
    gt_neighbor_normals: Tensor,
    lambda1: float,
    lambda2: float,
) -> Tensor:
    """DeepFit's consistency loss: ``(1/P) [-lambda1 sum_j log w_j
    + lambda2 sum_j w_j |n_gt,j x n_j|]`` per patch.

    The second term pulls the fitted surface towards the true one where the weights are large;
    the first keeps all weights from collapsing to their floor.

    Args:
        weights: (B, P) positive point weights.
        neighbor_normals: (B, P, 3) normals of the fitted jet at the patch points.
        gt_neighbor_normals: (B, P, 3) ground-truth normals of the patch points, in the same
            frame as ``neighbor_normals``.
        lambda1: weight of the log-weight term (paper: 0.05).
        lambda2: weight of the weighted normal-consistency term (paper: 0.25).

    Returns:
        (B,) the loss of each patch.
    """
    misfit = sine_loss(neighbor_normals, gt_neighbor_normals)  # (B, P)
    return (-lambda1 * weights.log() + lambda2 * weights * misfit).mean(-1)


def orthogonality_loss(transform: Tensor) -> Tensor:
    """Distance of transforms from orthogonality: ``||I - A A^T||_F``, with the matrix product.

    (The reference code multiplied element-wise, ``A * A^T``, which does not measure
    orthogonality: it is zero for any unit upper-triangular A, e.g. a shear.)

    Args:
        transform: (B, d, d).

    Returns:
        (B,) Frobenius norms; 0 for orthogonal matrices.
    """
    identity = torch.eye(transform.shape[-1], dtype=transform.dtype, device=transform.device)
    return torch.linalg.matrix_norm(identity - transform @ transform.transpose(1, 2))


def graphfit_loss(
    output: GraphFitOutput,
    gt_normal: Tensor,
    gt_neighbor_normals: Tensor,
    config: LossConfig,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The GraphFit training loss, averaged over the batch.

    ``total = mean_b [ sin(n_gt, n) + consistency + lambda3 |I - A1 A1^T|
    + lambda4 |I - A2 A2^T| ]``. A transform the model does not predict contributes 0. A1 is a
    rotation by construction (quaternion), so its term is zero up to rounding; it is kept
    because the paper's loss has it and it stays a cheap check on the input transform.

    Args:
        output: the model's output for B patches.
        gt_normal: (B, 3) ground-truth query normals, in the patch frame (as ``output.normal``).
        gt_neighbor_normals: (B, P, 3) ground-truth normals of all patch points, in the patch
            frame (as ``output.neighbor_normals``).
        config: the loss weights lambda1..lambda4.

    Returns:
        ``(total, terms)``: the scalar loss and its weighted parts, scalars keyed "normal",
        "consistency", "input_transform" and "feature_transform", which sum to ``total``.
    """
    zero = output.normal.new_zeros(())
    terms = {
        "normal": sine_loss(output.normal, gt_normal).mean(),
        "consistency": consistency_loss(
            output.weights,
            output.neighbor_normals,
            gt_neighbor_normals,
            config.lambda_log_weight,
            config.lambda_consistency,
        ).mean(),
        "input_transform": zero,
        "feature_transform": zero,
    }
    if output.input_transform is not None:
        terms["input_transform"] = (
            config.lambda_input_transform * orthogonality_loss(output.input_transform).mean()
        )
    if output.feature_transform is not None:
        terms["feature_transform"] = (
            config.lambda_feature_transform * orthogonality_loss(output.feature_transform).mean()
        )
    return sum(terms.values(), zero), terms
