"""graphfit::edge_mlp_max (the fused per-edge MLP and max-pool of GraphFit's inference) against
its pure-PyTorch twin, which writes the (B, P, k, C) edge activations out, on the shapes of the
small preset's second graph block: the k1 branch (one C x C layer) and the k2 branch with the
fuse conv (two layers).

    python benchmarks/bench_edge_mlp.py [--quick]
"""

import torch

from graphfit.ops import edge_mlp_max
from graphfit.ops.reference import edge_mlp_max_ref

from common import parse_args, pass_cases, print_environment, print_ratios, sweep

FULL_SIZE = (512, 128, 64, 20)  # patches B, points P, channels C, neighbours k1 (k2 = k1 / 2)
QUICK_SIZE = (32, 128, 64, 20)
NEGATIVE_SLOPE = 0.2  # GraphFit's graph blocks
IMPLEMENTATIONS = {"graphfit C++": edge_mlp_max, "reference (edge tensor)": edge_mlp_max_ref}


def branch_inputs(batch, points, channels, k, layers, generator):
    """(per_neighbor, per_center, idx, weights, shifts) of an MLP of ``layers`` C x C layers."""
    per_neighbor = torch.randn(batch, points, channels, generator=generator)
    per_center = torch.randn(batch, points, channels, generator=generator)
    idx = torch.randint(0, points, (batch, points, k), generator=generator)
    weights = [torch.randn(channels, channels, generator=generator) / channels**0.5] * layers
    shifts = [torch.randn(channels, generator=generator).expand(batch, points, -1)] * layers
    return per_neighbor, per_center, idx, weights, shifts


def check_against_reference(inputs):
    sample = [t[:8] for t in inputs[:3]] + [inputs[3], [s[:8] for s in inputs[4]]]
    torch.testing.assert_close(
        edge_mlp_max(*sample, NEGATIVE_SLOPE), edge_mlp_max_ref(*sample, NEGATIVE_SLOPE)
    )


def forward(implementation, inputs):
    with torch.no_grad():
        implementation(*inputs, NEGATIVE_SLOPE)


def main():
    args = parse_args(__doc__)
    batch, points, channels, k1 = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    generator = torch.Generator().manual_seed(0)
    branches = {
        f"k1={k1}, 1 layer": branch_inputs(batch, points, channels, k1, 1, generator),
        f"k2={k1 // 2}, 2 layers": branch_inputs(batch, points, channels, k1 // 2, 2, generator),
    }
    for inputs in branches.values():
        check_against_reference(inputs)
    print("check: both branches match the reference")
    for name, inputs in branches.items():
        label = f"edge_mlp_max B={batch}, P={points}, C={channels}, {name}"
        cases = pass_cases(IMPLEMENTATIONS, {"forward": forward}, inputs)
        rows = sweep(label, cases, dict.fromkeys(cases, batch), args.quick)
        print_ratios(label, rows, "graphfit C++", "patches")


if __name__ == "__main__":
    main()
