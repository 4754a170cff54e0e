"""graphfit.orient: closed shapes come out outward, open surfaces towards the direction (up);
viewpoints, one or one per point; directions; errors."""

import numpy as np
import pytest

from graphfit.orient import flip_curvatures, orient_normals, sign_agreement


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


def terrain(rng, count=4000):
    """A height field over [-1, 1]^2 with hills, valleys and a tilt; its upward normals."""
    x, y = rng.uniform(-1, 1, (2, count))
    height = 0.25 * np.sin(3 * x) * np.cos(2 * y) + 0.1 * x + 0.3 * y**2
    slope_x = 0.75 * np.cos(3 * x) * np.cos(2 * y) + 0.1
    slope_y = -0.5 * np.sin(3 * x) * np.sin(2 * y) + 0.6 * y
    up = np.stack([-slope_x, -slope_y, np.ones(count)], 1)
    return np.stack([x, y, height], 1), up / np.linalg.norm(up, axis=1, keepdims=True)


def plane(rng, count=3000):
    points = np.concatenate([rng.uniform(-1, 1, (count, 2)), np.zeros((count, 1))], 1)
    return points, np.tile([0.0, 0.0, 1.0], (count, 1))


def wall(rng, count, origin, along, height=1.0, width=2.0):
    """A vertical rectangle from ``origin``, ``width`` along the horizontal unit ``along``."""
    s, t = rng.uniform(0, 1, (2, count))
    along = np.asarray(along, dtype=float)
    points = np.asarray(origin) + width * s[:, None] * along + height * t[:, None] * [0, 0, 1]
    outside = np.cross([0.0, 0.0, 1.0], along)  # to the left of the wall's run
    return points, np.tile(outside, (count, 1))


def building(rng, roof=True):
    """The four walls of a 2 x 2 x 1 box run clockwise seen from above (so that the left of each
    wall is outside), with a flat roof and no floor (what a scan sees); outward normals."""
    corners = [(-1, -1, 0), (-1, 1, 0), (1, 1, 0), (1, -1, 0)]
    runs = [(0, 1, 0), (1, 0, 0), (0, -1, 0), (-1, 0, 0)]
    parts = [wall(rng, 1500, corner, run) for corner, run in zip(corners, runs, strict=True)]
    if roof:
        top, up = plane(rng, 1500)
        parts.append((top + [0, 0, 1.0], up))
    return np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])


def agreement(oriented, expected):
    return (np.einsum("ij,ij->i", oriented, expected) > 0).mean()


@pytest.mark.parametrize("surface", [terrain, plane])
@pytest.mark.parametrize("angle_noise", [0.0, 0.1])
def test_open_surfaces_come_out_upward(surface, angle_noise, rng):
    """A height field and a plane: all normals up (before the rule, MST turned 100% of such
    normals down). With a direction, towards it."""
    points, up = surface(rng)
    normals = scramble(up, rng, angle_noise)
    assert agreement(orient_normals(points, normals), up) > 0.999
    down = orient_normals(points, normals, direction=[0.2, 0.0, -1.0])
    assert agreement(down, -up) > 0.999


def test_a_tilted_open_surface_follows_the_direction(rng):
    """The plane stood on its side (normals along x): oriented towards +x when asked, and
    consistently signed whichever way."""
    points, normals = plane(rng)
    points, normals = points[:, [2, 0, 1]], normals[:, [2, 0, 1]]
    oriented = orient_normals(points, scramble(normals, rng), direction=(1, 0, 0.3))
    assert agreement(oriented, normals) > 0.999


def test_building_walls_come_out_facing_outside(rng):
    """Four walls and a roof: closed enough (one extreme point, on a wall's bottom edge, is off
    its axis): outward. Four walls without the roof are open, and no wall faces up: the outward
    vote decides, also outside."""
    for roof in (True, False):
        points, outward = building(rng, roof)
        oriented = orient_normals(points, scramble(outward, rng, 0.05))
        assert agreement(oriented, outward) > 0.999


def test_a_single_wall_is_consistent_and_follows_a_direction_that_faces_it(rng):
    """One vertical wall has no up side and no outside: the signs agree among themselves, and
    a direction (or a viewpoint) facing it picks the side."""
    points, outside = wall(rng, 3000, (0, 0, 0), (1, 0, 0))  # outside: +y
    normals = scramble(outside, rng, 0.05)
    consistent = orient_normals(points, normals)
    assert max(agreement(consistent, outside), agreement(consistent, -outside)) > 0.999
    towards_street = orient_normals(points, normals, direction=(0, 1, 0))
    assert agreement(towards_street, outside) > 0.999


def test_huge_and_tiny_coordinates(rng):
    """The neighbour graph is built on the cloud normalised by powers of two: coordinates of
    1e300 or 1e-300 units orient as at unit scale."""
    points, outward = ellipsoid(rng, 3000)
    normals = scramble(outward, rng, 0.05)
    expected = orient_normals(points, normals)
    for scale in (1e300, 1e-300):
        np.testing.assert_array_equal(orient_normals(points * scale, normals), expected)


def test_viewpoint(rng):
    points = np.concatenate([rng.uniform(-1, 1, (500, 2)), np.zeros((500, 1))], 1)
    normals = scramble(np.tile([0.0, 0.0, 1.0], (500, 1)), rng)
    below = orient_normals(points, normals, "viewpoint", viewpoint=np.array([0.0, 0.0, -5.0]))
    assert (below[:, 2] == -1).all()


def test_one_viewpoint_per_point(rng):
    """Sensor positions along a trajectory, one per point: half the points were seen from
    above, half from below."""
    points = np.concatenate([rng.uniform(-1, 1, (500, 2)), np.zeros((500, 1))], 1)
    normals = scramble(np.tile([0.0, 0.0, 1.0], (500, 1)), rng)
    sensors = points + np.where(np.arange(500)[:, None] < 250, 3.0, -3.0) * [0, 0.1, 1.0]
    oriented = orient_normals(points, normals, "viewpoint", viewpoint=sensors)
    np.testing.assert_array_equal(oriented[:, 2], np.where(np.arange(500) < 250, 1.0, -1.0))


def test_direction(rng):
    points, up = terrain(rng, 500)
    normals = scramble(up, rng)
    oriented = orient_normals(points, normals, "direction")
    assert (oriented[:, 2] > 0).all()
    east = orient_normals(points, normals, "direction", direction=[2.0, 0, 0])
    assert (east[:, 0] >= 0).all()


@pytest.mark.parametrize(
    "kwargs,error,message",
    [
        (
            {"normals": np.zeros((4, 3))},
            ValueError,
            r"expected points and normals of the same shape \(N, 3\), got \(5, 3\) and \(4, 3\)",
        ),
        (
            {"method": "poisson"},
            ValueError,
            r"expected method in \('viewpoint', 'direction', 'mst'\), got 'poisson'",
        ),
        ({"method": None}, ValueError, r"expected method in \('viewpoint', .*, got None"),
        (
            {"method": "viewpoint"},
            ValueError,
            r"method='viewpoint' needs viewpoint=\(x, y, z\) or one per point \(5, 3\), got None",
        ),
        (
            {"method": "viewpoint", "viewpoint": [1, 2]},
            ValueError,
            r"expected viewpoint of shape \(3,\) or \(5, 3\) \(one per point\), got shape \(2,\)",
        ),
        (
            {"method": "viewpoint", "viewpoint": [0.0, float("nan"), 1.0]},
            ValueError,
            r"expected a finite viewpoint, got \[0.0, nan, 1.0\] at row 0",
        ),
        (
            {"method": "viewpoint", "viewpoint": [[0.0, 0, 0]] * 3 + [[0, float("inf"), 0]] * 2},
            ValueError,
            r"expected a finite viewpoint, got \[0.0, inf, 0.0\] at row 3",
        ),
        (
            {"method": "viewpoint", "viewpoint": "above"},
            TypeError,
            "expected viewpoint as numbers, got 'above'",
        ),
        (
            {"viewpoint": [0, 0, 1]},
            ValueError,
            "viewpoint is only used with method='viewpoint', got method='mst'",
        ),
        (
            {"method": "viewpoint", "viewpoint": [0, 0, 1], "direction": [0, 0, 1]},
            ValueError,
            "direction is only used with method='direction' or 'mst', got method='viewpoint'",
        ),
        (
            {"method": "direction", "direction": [0, 1]},
            ValueError,
            r"expected direction of shape \(3,\), got shape \(2,\)",
        ),
        (
            {"direction": [0, 0, 0]},
            ValueError,
            r"expected a finite non-zero direction, got \[0.0, 0.0, 0.0\]",
        ),
        (
            {"method": "direction", "direction": [0, float("nan"), 1]},
            ValueError,
            r"expected a finite non-zero direction, got \[0.0, nan, 1.0\]",
        ),
        ({"neighbors": 1}, ValueError, r"expected neighbors in \[2, 5\], got 1"),
    ],
)
def test_errors(kwargs, error, message, rng):
    arguments = {"points": rng.normal(size=(5, 3)), "normals": rng.normal(size=(5, 3)), **kwargs}
    with pytest.raises(error, match="orient_normals: " + message):
        orient_normals(**arguments)


def test_sign_agreement_reads_the_sides_of_a_sharp_edge():
    """A convex edge between the faces x = 1 and y = 1: their outward normals are perpendicular,
    and the offset across the edge says that they face the same side (+1/2); one of them flipped
    gives -1/2. Parallel normals with a tangent offset agree fully."""
    outward_x, outward_y = np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]])
    across = np.array([[-1.0, 1.0, 0]]) / np.sqrt(2)  # from (1, 0.9, 0) to (0.9, 1, 0)
    np.testing.assert_allclose(sign_agreement(outward_x, outward_y, across), [0.5])
    np.testing.assert_allclose(sign_agreement(outward_x, -outward_y, across), [-0.5])
    tangent = np.array([[0, 1.0, 0]])
    np.testing.assert_allclose(sign_agreement(outward_x, outward_x, tangent), [1.0])


def test_flip_curvatures_negates_and_reorders_only_the_flipped_rows():
    curvatures = np.array([[2.0, 1.0], [3.0, -1.0]])
    flipped = flip_curvatures(curvatures, np.array([True, False]))
    np.testing.assert_array_equal(flipped, [[-1.0, -2.0], [3.0, -1.0]])
    np.testing.assert_array_equal(curvatures, [[2.0, 1.0], [3.0, -1.0]])  # a copy
