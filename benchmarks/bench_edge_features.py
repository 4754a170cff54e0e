"""graphfit::edge_features against the DGCNN-style reference (matmul distances, topk/sort,
gather), forward and forward+backward.

    python benchmarks/bench_edge_features.py [--quick]
"""

import torch

from graphfit.ops import edge_features
from graphfit.ops.reference import edge_features_ref

from common import parse_args, pass_cases, print_environment, print_ratios, sweep

FULL_SIZE = (256, 64, 256, 40)  # patches B, channels C, points P, neighbours k (the issue's)
QUICK_SIZE = (16, 64, 128, 20)
IMPLEMENTATIONS = {"graphfit C++": edge_features, "DGCNN-style reference": edge_features_ref}


def check_against_reference(features, k):
    sample = features[:8]
    ours = edge_features(sample, k)
    expected = edge_features_ref(sample, k)
    assert torch.equal(ours.idx, expected.idx), "neighbour indices differ from the reference"
    torch.testing.assert_close(ours.edges, expected.edges, rtol=0, atol=0)
    print("check: indices and edges equal to the reference")


def forward(implementation, features, k):
    with torch.no_grad():
        implementation(features, k)


def forward_backward(implementation, features, k):
    leaf = features.detach().requires_grad_()
    edges = implementation(leaf, k).edges
    edges.backward(torch.ones_like(edges))


def main():
    args = parse_args(__doc__)
    batch, channels, points, k = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    features = torch.randn(batch, channels, points, generator=torch.Generator().manual_seed(0))
    check_against_reference(features, k)
    label = f"edge_features B={batch}, C={channels}, P={points}, k={k}"
    passes = {"forward": forward, "forward+backward": forward_backward}
    cases = pass_cases(IMPLEMENTATIONS, passes, features, k)
    rows = sweep(label, cases, dict.fromkeys(cases, batch), args.quick)
    print_ratios(label, rows, "graphfit C++", "patches")


if __name__ == "__main__":
    main()
