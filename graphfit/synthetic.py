"""Synthetic surfaces with exact normals, shared by the tests, the benchmarks and the
noise level of :mod:`graphfit.support` (which evaluates its height fields).

Every generator takes an explicit ``torch.Generator`` so that results are reproducible.
"""

import math

import torch
from torch import Tensor

from graphfit.ops import jet_monomials, jet_order_of

__all__ = [
    "evaluate_height_field",
    "height_field_normals",
    "height_field_patches",
    "sphere_cloud",
]

# Highest order of the height fields (beyond the jet fit's 4, for data of higher degree).
_MAX_ORDER = 7


def evaluate_height_field(coefficients: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Values of the jets with ``coefficients`` (B, n_coef) at (x, y) of shape (B, P).

    Raises:
        ValueError: ``coefficients`` is not (B, n_coef) with n_coef the coefficient count of a
            jet of order 0 to 7 (1, 3, 6, 10, ...).
    """
    order = _order_of(coefficients, "evaluate_height_field")
    return sum(
        coefficients[:, k, None] * x**a * y**b for k, (a, b) in enumerate(jet_monomials(order))
    )


def height_field_normals(coefficients: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """Exact unit normals normalize(-f_x, -f_y, 1) (B, P, 3) of the jets at (x, y).

    Raises:
        ValueError: as for :func:`evaluate_height_field`.
    """
    order = _order_of(coefficients, "height_field_normals")
    slope_x = torch.zeros_like(x)
    slope_y = torch.zeros_like(y)
    for k, (a, b) in enumerate(jet_monomials(order)):
        if a:
            slope_x = slope_x + a * coefficients[:, k, None] * x ** (a - 1) * y**b
        if b:
            slope_y = slope_y + b * coefficients[:, k, None] * x**a * y ** (b - 1)
    normals = torch.stack([-slope_x, -slope_y, torch.ones_like(x)], -1)
    return torch.nn.functional.normalize(normals, dim=-1)


def height_field_patches(
    coefficients: Tensor,
    points: int,
    generator: torch.Generator,
    noise: float = 0.0,
) -> Tensor:
    """Patches (B, P, 3) sampled on the height fields z = f(x, y) of ``coefficients`` (B, n_coef):
    (x, y) uniform in the unit disk, the first point at the origin (x = y = 0), z perturbed by
    Gaussian noise of standard deviation ``noise``."""
    batch = coefficients.shape[0]
    dtype = coefficients.dtype
    radius = torch.rand(batch, points, generator=generator, dtype=dtype).sqrt()
    angle = 2 * math.pi * torch.rand(batch, points, generator=generator, dtype=dtype)
    radius[:, 0] = 0
    x, y = radius * angle.cos(), radius * angle.sin()
    z = evaluate_height_field(coefficients, x, y)
    z = z + noise * torch.randn(batch, points, generator=generator, dtype=dtype)
    return torch.stack([x, y, z], -1)


def sphere_cloud(
    count: int, generator: torch.Generator, radius: float = 1.0, dtype=torch.float64
) -> tuple[Tensor, Tensor]:
    """``count`` points uniform on a sphere about the origin, and their outward unit normals."""
    normals = torch.nn.functional.normalize(
        torch.randn(count, 3, generator=generator, dtype=dtype), dim=-1
    )
    return radius * normals, normals


def _order_of(coefficients: Tensor, owner: str) -> int:
    """The order of the jets of ``coefficients`` (B, n_coef), or a ValueError naming ``owner``."""
    order = jet_order_of(coefficients.shape[-1], _MAX_ORDER) if coefficients.dim() == 2 else None
    if order is None:
        counts = ", ".join(str(len(jet_monomials(k))) for k in range(_MAX_ORDER + 1))
        raise ValueError(
            f"{owner}: expected coefficients of shape (B, n_coef) with n_coef in ({counts}) "
            f"(a jet of order 0 to {_MAX_ORDER}), got shape {tuple(coefficients.shape)}"
        )
    return order
