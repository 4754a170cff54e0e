"""graphfit::feature_knn against the DGCNN-style reference (matmul distances and a sort).

python benchmarks/bench_feature_knn.py [--quick]
"""

import torch

from graphfit.ops import feature_knn
from graphfit.ops.reference import feature_knn_ref

from common import parse_args, print_environment, print_ratios, sweep

FULL_SIZE = (256, 64, 256, 40)  # patches B, channels C, points P, neighbours k (the issue's)
QUICK_SIZE = (16, 64, 128, 20)


def check_against_reference(features, k):
    sample = features[:8]
    assert torch.equal(feature_knn(sample, k), feature_knn_ref(sample, k)), (
        "neighbour indices differ from the reference"
    )
    print("check: indices equal to the reference")


def main():
    args = parse_args(__doc__)
    batch, channels, points, k = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    features = torch.randn(batch, channels, points, generator=torch.Generator().manual_seed(0))
    check_against_reference(features, k)
    label = f"feature_knn B={batch}, C={channels}, P={points}, k={k}"
    cases = {
        "graph": {
            "graphfit C++": lambda: feature_knn(features, k),
            "DGCNN-style reference": lambda: feature_knn_ref(features, k),
        }
    }
    rows = sweep(label, cases, {"graph": batch}, args.quick)
    print_ratios(label, rows, "graphfit C++", "patches")


if __name__ == "__main__":
    main()
