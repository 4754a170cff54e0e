"""graphfit::jet_fit against pure-PyTorch solvers, forward and forward+backward.

    python benchmarks/bench_jet_fit.py [--quick]

Columns: the C++ operator; graphfit.ops.reference.jet_fit_ref; and a DeepFit-style torch solver
(normal equations by batched matrix products, torch.linalg.solve, no degeneracy handling), the
fastest plain-PyTorch formulation we know.
"""

import torch

from graphfit.ops import jet_fit, jet_monomials
from graphfit.ops.reference import jet_fit_ref
from graphfit.synthetic import height_field_patches

from common import parse_args, pass_cases, print_environment, print_ratios, sweep

ORDER = 3
FULL_SIZE = (16384, 256)  # patches, points per patch (the benchmark)
QUICK_SIZE = (1024, 64)
NOISE = 0.01


def deepfit_style_solver(points, weights, order):
    """Weighted normal equations with bmm + torch.linalg.solve, as the DeepFit code solves them
    (conditioned by h like the reference), returning beta, normal and neighbour normals."""
    x, y, z = points.unbind(-1)
    h = ((x.abs().mean(-1) + y.abs().mean(-1)) / 2).detach()[:, None]
    u, v = x / h, y / h
    powers = jet_monomials(order)
    basis = torch.stack([u**a * v**b for a, b in powers], -1)  # (B, P, n)
    weighted = basis * weights[..., None]
    gamma = torch.linalg.solve(
        weighted.transpose(1, 2) @ basis, (weighted.transpose(1, 2) @ z[..., None])
    )[..., 0]
    degrees = torch.tensor([a + b for a, b in powers])
    beta = gamma / h**degrees
    slope_x = (
        sum(
            gamma[:, k, None] * a * u ** max(a - 1, 0) * v**b
            for k, (a, b) in enumerate(powers)
            if a
        )
        / h
    )
    slope_y = (
        sum(
            gamma[:, k, None] * b * u**a * v ** max(b - 1, 0)
            for k, (a, b) in enumerate(powers)
            if b
        )
        / h
    )
    ones = torch.ones_like(beta[:, 1])
    normal = torch.nn.functional.normalize(
        torch.stack([-beta[:, 1], -beta[:, 2], ones], -1), dim=-1
    )
    neighbor = torch.nn.functional.normalize(
        torch.stack([-slope_x, -slope_y, torch.ones_like(slope_x)], -1), dim=-1
    )
    return beta, normal, neighbor


IMPLEMENTATIONS = {
    "graphfit C++": jet_fit,
    "reference.py": jet_fit_ref,
    "DeepFit-style torch": deepfit_style_solver,
}


def make_inputs(batch, points, dtype):
    generator = torch.Generator().manual_seed(0)
    coefficients = 0.3 * torch.randn(batch, 10, generator=generator, dtype=dtype)
    patches = height_field_patches(coefficients, points, generator, NOISE)
    weights = 0.01 + torch.rand(batch, points, generator=generator, dtype=dtype)
    return patches, weights


def check_against_reference(patches, weights):
    """Refuses to time a wrong kernel: all implementations agree on a slice of the inputs."""
    sample = slice(0, 256)
    expected = jet_fit_ref(patches[sample].double(), weights[sample].double(), ORDER)
    for name, implementation in IMPLEMENTATIONS.items():
        beta, normal, neighbor = implementation(patches[sample], weights[sample], ORDER)[:3]
        torch.testing.assert_close(
            normal.double(),
            expected.normal,
            rtol=0,
            atol=1e-3,
            msg=f"{name}: normals differ from the reference",
        )
        torch.testing.assert_close(
            neighbor.double(),
            expected.neighbor_normals,
            rtol=0,
            atol=1e-3,
            msg=f"{name}: neighbour normals differ",
        )
    print("check: all implementations agree with the float64 reference (atol 1e-3 on normals)")


def forward(implementation, patches, weights):
    with torch.no_grad():
        implementation(patches, weights, ORDER)


def forward_backward(implementation, patches, weights):
    patches = patches.detach().requires_grad_()
    weights = weights.detach().requires_grad_()
    _, normal, neighbor = implementation(patches, weights, ORDER)[:3]
    (normal.sum() + neighbor.sum()).backward()


def main():
    args = parse_args(__doc__)
    dtype = torch.float32
    batch, points = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(dtype)
    patches, weights = make_inputs(batch, points, dtype)
    check_against_reference(patches, weights)
    label = f"jet_fit order {ORDER}, B={batch}, P={points}"
    passes = {"forward": forward, "forward+backward": forward_backward}
    cases = pass_cases(IMPLEMENTATIONS, passes, patches, weights)
    rows = sweep(label, cases, dict.fromkeys(cases, batch), args.quick)
    print_ratios(
        f"jet_fit B={batch} P={points} order {ORDER} {dtype}", rows, "graphfit C++", "patches"
    )


if __name__ == "__main__":
    main()
