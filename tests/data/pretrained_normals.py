"""Writes pretrained_normals.npz: the shipped model's normals (graphfit.estimate_normals, float32
precision, progress off) on two small synthetic clouds, with the automatic patches and the
model's own. Run it whenever the shipped weights change, with the code that ships them:

    python tests/data/pretrained_normals.py tests/data/pretrained_normals.npz

tests/test_pretrained.py compares today's normals with it: any later change of the code that
moves the shipped model's normals beyond float32 rounding fails there. The file in the
repository holds the normals of the weights of 2026-12-15 (campaign step 73,710; see
graphfit/pretrained/README.md) with the automatic patches of 2026-12-25 (3P/4 on clean clouds),
written on an AMD EPYC with AVX2, x86-64-v3 build.
"""

import sys

import numpy as np
import torch

import graphfit
from graphfit.synthetic import sphere_cloud

POINTS = 200
NOISE = 0.05  # of the radius: a noisy sphere


def clouds() -> dict[str, np.ndarray]:
    """A clean and a noisy sphere of radius 1, 200 points each, float64, seeded."""
    generator = torch.Generator().manual_seed(0)
    sphere, _ = sphere_cloud(POINTS, generator)
    noise = torch.randn(POINTS, 3, generator=generator, dtype=torch.float64)
    return {"sphere": sphere.numpy(), "noisy": (sphere + NOISE * noise).numpy()}


def normals() -> dict[str, np.ndarray]:
    """'<cloud>_<patch_neighbors>' -> (200, 3) float64 normals."""
    return {
        f"{name}_{sampling}": graphfit.estimate_normals(
            points, progress=False, precision="float32", patch_neighbors=sampling
        )
        for name, points in clouds().items()
        for sampling in ("auto", "model")
    }


if __name__ == "__main__":
    np.savez_compressed(sys.argv[1], **normals())
