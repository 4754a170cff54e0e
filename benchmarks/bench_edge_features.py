"""graphfit::edge_features against the DGCNN-style reference (matmul distances, topk/sort,
gather), forward and forward+backward.

    python benchmarks/bench_edge_features.py [--quick]
"""

import torch
import torch.utils.benchmark as benchmark

from common import Row, parse_args, print_environment, print_ratios, thread_counts, time_it
from graphfit.ops import edge_features
from graphfit.ops.reference import edge_features_ref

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


def main():
    args = parse_args(__doc__)
    batch, channels, points, k = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    features = torch.randn(batch, channels, points, generator=torch.Generator().manual_seed(0))
    check_against_reference(features, k)
    label = f"edge_features B={batch}, C={channels}, P={points}, k={k}"
    measurements, rows = [], []
    for pass_name in ("forward", "forward+backward"):
        for threads in thread_counts():
            seconds = {}
            for name, implementation in IMPLEMENTATIONS.items():
                if pass_name == "forward":
                    def fn(implementation=implementation):
                        with torch.no_grad():
                            implementation(features, k)
                else:
                    def fn(implementation=implementation):
                        leaf = features.detach().requires_grad_()
                        edges = implementation(leaf, k).edges
                        edges.backward(torch.ones_like(edges))
                measurement = time_it(fn, label, f"{pass_name}, {threads} threads", name,
                                      threads, args.quick)
                measurements.append(measurement)
                seconds[name] = measurement.median
            rows.append(Row(f"{pass_name}, {threads} thr", batch, seconds))
    benchmark.Compare(measurements).print()
    print_ratios(label, rows, "graphfit C++", "patches")


if __name__ == "__main__":
    main()
