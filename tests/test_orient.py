"""graphfit.orient: closed shapes come out with outward normals; viewpoint orientation; errors."""

import numpy as np
import pytest

import graphfit.ops._patches
from graphfit.orient import orient_normals


def ellipsoid(rng, count=5000, axes=(1.0, 2.0, 0.5)):
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    points = direction * np.array(axes)
    outward = points / np.square(axes)
    return points, outward / np.linalg.norm(outward, axis=1, keepdims=True)


def torus(rng, count=8000, major=1.0, minor=0.35):
    u, v = rng.uniform(0, 2 * np.pi, (2, count))
    ring = np.stack([np.cos(u), np.sin(u), np.zeros(count)], 1)
    outward = ring * np.cos(v)[:, None] + np.array([0, 0, 1.0]) * np.sin(v)[:, None]
    return major * ring + minor * outward, outward


def scramble(normals, rng, angle_noise=0.0):
    """Random signs, and optionally perturbed directions (like estimated normals)."""
    noisy = normals + angle_noise * rng.normal(size=normals.shape)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    return noisy * rng.choice([-1.0, 1.0], size=(len(normals), 1))


@pytest.mark.parametrize("shape", [ellipsoid, torus])
@pytest.mark.parametrize("angle_noise", [0.0, 0.1])
def test_closed_shapes_come_out_outward(shape, angle_noise, rng):
    points, outward = shape(rng)
    oriented = orient_normals(points, scramble(outward, rng, angle_noise))
    agreement = np.einsum("ij,ij->i", oriented, outward) > 0
    assert agreement.mean() > 0.999


def test_separate_parts_are_each_outward(rng):
    first, first_out = ellipsoid(rng, 3000)
    second, second_out = ellipsoid(rng, 3000)
    points = np.concatenate([first, second + np.array([10.0, 0, 0])])
    outward = np.concatenate([first_out, second_out])
    oriented = orient_normals(points, scramble(outward, rng))
    assert (np.einsum("ij,ij->i", oriented, outward) > 0).all()


def test_a_wrong_normal_at_the_top_does_not_turn_the_shape_inside_out(rng):
    """The highest point's normal is nearly horizontal and points slightly down (a noisy
    estimate; its true normal is +z): the extreme points' vote still orients the shape
    outward."""
    points, outward = ellipsoid(rng)
    normals = scramble(outward, rng)
    top = np.argmax(points[:, 2])
    normals[top] = np.array([-1.0, 0.0, -0.02]) / np.hypot(1.0, 0.02)
    oriented = orient_normals(points, normals)
    agreement = np.einsum("ij,ij->i", oriented, outward) > 0
    assert agreement.mean() > 0.999


def test_many_parts(rng):
    """500 separate small spheres, each outward (one search for all parts, not one per part)."""
    sphere, sphere_out = ellipsoid(rng, 40, (0.01, 0.01, 0.01))
    centres = rng.uniform(0, 100, size=(500, 1, 3))
    points = (sphere[None] + centres).reshape(-1, 3)
    outward = np.broadcast_to(sphere_out, (500, 40, 3)).reshape(-1, 3)
    oriented = orient_normals(points, scramble(outward, rng), neighbors=6)
    assert (np.einsum("ij,ij->i", oriented, outward) > 0).mean() > 0.99


def test_neighbor_queries_in_chunks_change_nothing(rng, monkeypatch):
    points, outward = ellipsoid(rng, 3000)
    normals = scramble(outward, rng, 0.1)
    expected = orient_normals(points, normals)
    monkeypatch.setattr(graphfit.ops._patches, "_CENTERS_PER_QUERY", 257)
    np.testing.assert_array_equal(orient_normals(points, normals), expected)


def test_viewpoint(rng):
    points = np.concatenate([rng.uniform(-1, 1, (500, 2)), np.zeros((500, 1))], 1)
    normals = scramble(np.tile([0.0, 0.0, 1.0], (500, 1)), rng)
    below = orient_normals(points, normals, "viewpoint", viewpoint=np.array([0.0, 0.0, -5.0]))
    assert (below[:, 2] == -1).all()


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (
            {"normals": np.zeros((4, 3))},
            r"expected points and normals of the same shape \(N, 3\), got \(5, 3\) and \(4, 3\)",
        ),
        ({"method": "poisson"}, r"expected method in \('viewpoint', 'mst'\), got 'poisson'"),
        ({"method": "viewpoint"}, r"the 'viewpoint' method needs viewpoint=\(x, y, z\), got None"),
        (
            {"method": "viewpoint", "viewpoint": [1, 2]},
            r"the 'viewpoint' method needs viewpoint=\(x, y, z\), got \[1, 2\]",
        ),
        ({"neighbors": 1}, r"expected neighbors in \[2, 5\], got 1"),
    ],
)
def test_errors(kwargs, message, rng):
    arguments = {"points": rng.normal(size=(5, 3)), "normals": rng.normal(size=(5, 3)), **kwargs}
    with pytest.raises(ValueError, match="orient_normals: " + message):
        orient_normals(**arguments)
