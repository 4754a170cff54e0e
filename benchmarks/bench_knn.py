"""graphfit kNN queries (KDTree.knn) against scipy's cKDTree.query and against the indices of
KDTree.extract_patches (what plain-neighbour callers used before graphfit::knn).

    python benchmarks/bench_knn.py [--quick]

All three give the k nearest neighbours of each query point of the cloud; extract_patches also
makes the PCA frame and the patch of each, which a plain kNN does not need.
"""

import numpy as np
import torch
from scipy.spatial import cKDTree

from graphfit.ops import KDTree

from common import parse_args, print_environment, print_ratios, scan_like_cloud, sweep

FULL_SIZE = (1_000_000, 200_000, 16)  # cloud points, queries, k (orientation's graph)
QUICK_SIZE = (100_000, 20_000, 16)


def check_against_scipy(tree: KDTree, scipy_tree: cKDTree, cloud: np.ndarray, queries, k):
    """Refuses to time a wrong kernel: the same neighbour sets and squared distances."""
    sample = queries[:1000]
    ours = tree.knn(sample, k)
    distances, idx = scipy_tree.query(cloud[sample.numpy()], k)
    assert all(set(a) == set(b) for a, b in zip(ours.idx.numpy(), idx, strict=True)), (
        "neighbour sets differ"
    )
    np.testing.assert_allclose(ours.sqdist.numpy(), distances**2, rtol=1e-5, atol=1e-9)
    print("check: neighbour sets and squared distances equal to cKDTree's")


def main():
    args = parse_args(__doc__)
    cloud_size, query_count, k = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    generator = torch.Generator().manual_seed(0)
    points = scan_like_cloud(cloud_size, generator)
    queries = torch.randperm(cloud_size, generator=generator)[:query_count]
    cloud = points.numpy()
    tree = KDTree(points)
    scipy_tree = cKDTree(cloud)
    check_against_scipy(tree, scipy_tree, cloud, queries, k)
    label = f"knn: N={cloud_size:,}, Q={query_count:,}, k={k}"
    cases = {
        "query knn": {
            "graphfit C++": lambda: tree.knn(queries, k),
            "scipy cKDTree": lambda: scipy_tree.query(cloud[queries.numpy()], k, workers=-1),
            "extract_patches idx": lambda: tree.extract_patches(queries, k).idx,
        }
    }
    rows = sweep(label, cases, {"query knn": query_count}, args.quick)
    print("(scipy's query uses workers=-1, all cores, whatever the torch thread count)")
    print_ratios(label, rows, "graphfit C++", "queries")


if __name__ == "__main__":
    main()
