"""Writes the demo point cloud shipped in the package (graphfit/demo_data/pinion.npz).

    python scripts/make_demo_cloud.py /path/to/shared/data/meshes/train/pinion.off

pinion (a CAD gear with sharp edges, CC0, from CGAL's example data) is one of the validation
meshes that training holds out, so the shipped model never saw it. 20,000 points sampled
uniformly by area with their triangles' normals as ground truth, then Gaussian noise of 0.125% of
the bounding-box diagonal (PCPNet's "low" level) on the positions; seeded, reproducible.
"""

import argparse
from pathlib import Path

import numpy as np

from graphfit.data.meshes import NOISE_LEVELS, add_gaussian_noise, load_mesh, sample_surface

POINT_COUNT = 20_000
SEED = 2022
OUTPUT = Path(__file__).resolve().parent.parent / "graphfit" / "demo_data" / "pinion.npz"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("mesh", type=Path)
    args = parser.parse_args()
    rng = np.random.default_rng(SEED)
    vertices, faces = load_mesh(args.mesh)
    points, normals, _ = sample_surface(vertices, faces, POINT_COUNT, rng)
    noisy = add_gaussian_noise(points, NOISE_LEVELS["low"], rng)
    np.savez_compressed(OUTPUT, points=noisy.astype(np.float32), normals=normals.astype(np.float32))
    print(f"wrote {OUTPUT} ({OUTPUT.stat().st_size / 1024:.0f} KB)")


if __name__ == "__main__":
    main()
