"""One training step and one validation pass: what the run loop repeats."""

import math
from collections.abc import Sequence

import torch

from graphfit.data.sampler import PatchBatch
from graphfit.losses import LossConfig, graphfit_loss
from graphfit.metrics import PGP_THRESHOLDS_DEG, angle_errors_deg
from graphfit.nn.fused import for_inference
from graphfit.nn.model import GraphFit
from graphfit.nn.precision import autocast_for

__all__ = ["training_step", "validate"]


def training_step(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: PatchBatch,
    loss: LossConfig,
    precision: str = "float32",
) -> dict[str, float]:
    """One optimisation step on a batch: forward, :func:`graphfit_loss`, backward, update.

    Args:
        model: the network (put in training mode), or its ``torch.compile`` wrapper.
        optimizer: over the model's parameters.
        batch: on the model's device.
        loss: the loss weights.
        precision: "float32", or "bfloat16" for the forward pass's network products under
            autocast (the loss, the jet fit and the float32 weights untouched).

    Returns:
        ``{"loss": total, "normal": ..., "consistency": ..., "input_transform": ...,
        "feature_transform": ...}`` as floats, the values before the update.

    Raises:
        FloatingPointError: if the loss is not finite; the parameters are then left unchanged.
    """
    model.train()
    optimizer.zero_grad(set_to_none=True)
    with autocast_for(precision, batch.points.device):
        output = model(batch.points)
    total, terms = graphfit_loss(output, batch.gt_normal, batch.gt_neighbor_normals, loss)
    values = {"loss": total.item(), **{name: term.item() for name, term in terms.items()}}
    if not math.isfinite(values["loss"]):
        raise FloatingPointError(f"training_step: the loss is not finite: {values}")
    total.backward()
    optimizer.step()
    return values


@torch.no_grad()
def validate(model: GraphFit, batches: Sequence[PatchBatch], batch_size: int) -> dict[str, float]:
    """Angle errors of the model's normals on fixed patches, without gradients, on its
    inference copy (:func:`graphfit.nn.fused.for_inference`: eval mode, the fused kernels).

    Args:
        model: the network (untouched: its copy runs).
        batches: the validation patches (:meth:`PatchSampler.fixed_patches`: one batch per
            patch size), on the model's device.
        batch_size: patches per forward pass.

    Returns:
        ``{"rmse_deg": ..., "pgp5": ..., "pgp10": ...}``: the mean over shapes of each shape's
        RMSE of the unoriented angle (the PCPNet protocol), and the shares of patches with an
        error below 5 and 10 degrees (over all patches).
    """
    network = for_inference(model)
    normals = torch.cat(
        [network(chunk).normal for batch in batches for chunk in batch.points.split(batch_size)]
    )
    truth = torch.cat([batch.gt_normal for batch in batches])
    errors = angle_errors_deg(normals, truth).cpu()  # (V,) float64
    shapes = torch.cat([batch.shape_index for batch in batches]).cpu()
    counts = torch.bincount(shapes)
    sums = torch.zeros(len(counts), dtype=torch.float64).index_add_(0, shapes, errors.square())
    present = counts > 0
    result = {"rmse_deg": (sums[present] / counts[present]).sqrt().mean().item()}
    for threshold in PGP_THRESHOLDS_DEG:
        result[f"pgp{threshold:g}"] = (errors < threshold).double().mean().item()
    return result
