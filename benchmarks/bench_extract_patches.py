"""graphfit patch extraction against scipy's cKDTree plus numpy/torch post-processing.

    python benchmarks/bench_extract_patches.py [--quick]

Both paths produce the same thing: the k nearest neighbours of each centre, centred on it, divided
by the largest distance, rotated into the PCA frame. The scipy path is cKDTree.query(workers=-1)
followed by a numpy gather and torch.linalg.eigh on the 3x3 covariances. Tree construction is
timed separately from the queries, since a cloud is indexed once and queried in many batches.
"""

import math

import numpy as np
import torch
from scipy.spatial import cKDTree

from graphfit.ops import KDTree, extract_patches

from common import parse_args, print_environment, print_ratios, scan_like_cloud, sweep

FULL_SIZE = (1_000_000, 100_000, 256)  # cloud points, centres, k (the benchmark)
QUICK_SIZE = (100_000, 10_000, 64)


def scipy_patches(tree: cKDTree, cloud: np.ndarray, centers: np.ndarray, k: int):
    """cKDTree query + numpy gather/normalisation + batched eigh: the same outputs as the op."""
    _, idx = tree.query(cloud[centers], k, workers=-1)
    offsets = cloud[idx] - cloud[centers][:, None, :]  # (Q, k, 3)
    scale = np.linalg.norm(offsets, axis=-1).max(-1)
    centered = offsets - offsets.mean(1, keepdims=True)
    covariance = torch.from_numpy(np.einsum("qki,qkj->qij", centered, centered))
    _, vectors = torch.linalg.eigh(covariance)
    frame = vectors.flip(-1).numpy()  # columns by decreasing variance
    patches = np.einsum("qki,qij->qkj", offsets, frame) / scale[:, None, None]
    return idx, patches, frame, scale


def check_against_scipy(points, centers, k):
    """Refuses to time a wrong kernel: same neighbour sets and the same patches up to axis signs."""
    sample = centers[:500]
    ours = extract_patches(points, sample, k)
    cloud = points.numpy()
    idx, patches, _, scale = scipy_patches(cKDTree(cloud), cloud, sample.numpy(), k)
    assert all(set(a) == set(b) for a, b in zip(ours.idx.numpy(), idx, strict=True)), (
        "neighbour sets differ"
    )
    np.testing.assert_allclose(ours.scale.numpy(), scale, rtol=1e-5)
    np.testing.assert_allclose(
        np.abs(ours.patches.numpy()).sum(1), np.abs(patches).sum(1), rtol=1e-3, atol=1e-3 * k
    )
    print("check: neighbour sets equal to cKDTree's; scales and patch spreads agree")


def main():
    args = parse_args(__doc__)
    cloud_size, query_count, k = QUICK_SIZE if args.quick else FULL_SIZE
    print_environment(torch.float32)
    generator = torch.Generator().manual_seed(0)
    points = scan_like_cloud(cloud_size, generator)
    centers = torch.randperm(cloud_size, generator=generator)[:query_count]
    check_against_scipy(points, centers, k)
    cloud = points.numpy()
    scipy_tree = cKDTree(cloud)
    our_tree = KDTree(points)
    label = f"patches: N={cloud_size:,}, Q={query_count:,}, k={k}"
    cases = {
        "build tree": {
            "graphfit C++": lambda: KDTree(points),
            "scipy cKDTree + numpy": lambda: cKDTree(cloud),
        },
        "query patches": {
            "graphfit C++": lambda: our_tree.extract_patches(centers, k),
            "scipy cKDTree + numpy": lambda: scipy_patches(scipy_tree, cloud, centers.numpy(), k),
        },
    }
    rows = sweep(label, cases, {"build tree": cloud_size, "query patches": query_count}, args.quick)
    print("(scipy's query uses workers=-1, all cores, whatever the torch thread count)")
    print_ratios(label, rows, "graphfit C++", "items")
    print(
        f"rates: 'build tree' items are points indexed; 'query patches' items are patches; "
        f"ln(N) = {math.log(cloud_size):.1f}"
    )


if __name__ == "__main__":
    main()
