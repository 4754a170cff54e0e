"""torch.library.opcheck for every graphfit operator (schemas, fake kernels, autograd
registration), over shared sample inputs with and without requires_grad."""

import pytest
import torch

import graphfit.ops  # noqa: F401  (registers the fake kernels and autograd formulas)
from graphfit.synthetic import height_field_patches


def jet_samples():
    generator = torch.Generator().manual_seed(0)
    for requires_grad in (False, True):
        for dtype in (torch.float32, torch.float64):
            coefficients = torch.randn(5, 10, generator=generator, dtype=dtype)
            points = height_field_patches(coefficients, 24, generator, noise=0.01)
            weights = torch.rand(5, 24, generator=generator, dtype=dtype) + 0.01
            yield (points.requires_grad_(requires_grad), weights.requires_grad_(requires_grad), 3)


def feature_samples():
    generator = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        yield (torch.randn(3, 6, 20, generator=generator, dtype=dtype), 5)


@pytest.mark.parametrize("args", list(jet_samples()))
def test_jet_fit(args):
    torch.library.opcheck(torch.ops.graphfit.jet_fit.default, args)


def test_jet_fit_backward():
    points, weights, order = next(jet_samples())
    fit = torch.ops.graphfit.jet_fit(points, weights, order)
    grads = [torch.randn_like(t) for t in fit[:3]]
    torch.library.opcheck(
        torch.ops.graphfit._jet_fit_backward.default, (*grads, points, weights, fit[3], order)
    )


@pytest.mark.parametrize("args", list(feature_samples()))
def test_feature_knn(args):
    torch.library.opcheck(torch.ops.graphfit.feature_knn.default, args)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_knn(dtype):
    points = torch.randn(200, 3, dtype=dtype)
    torch.library.opcheck(torch.ops.graphfit.knn.default, (points, torch.arange(0, 200, 3), 12))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_extract_patches(dtype):
    points = torch.randn(200, 3, dtype=dtype)
    torch.library.opcheck(
        torch.ops.graphfit.extract_patches.default, (points, torch.arange(0, 200, 3), 12)
    )
