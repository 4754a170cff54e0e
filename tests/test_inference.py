"""graphfit.estimate_normals: types, invariances, errors, and the shipped model's accuracy."""

import copy
import math

import numpy as np
import pytest
import torch

from graphfit import inference, network_passes
from graphfit.data import interleaved_patches, to_world_frame
from graphfit.demo import load_demo_cloud
from graphfit.inference import estimate_normals, load_pretrained, patch_sampling
from graphfit.inputs import normalise_cloud
from graphfit.metrics import angle_errors_deg, rmse_deg
from graphfit.network_passes import FRAME_FLIPS, add_aligned, cover_queries
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling
from graphfit.nn.precision import native_bfloat16
from graphfit.ops import KDTree
from graphfit.synthetic import sphere_cloud


@pytest.mark.parametrize("as_tensor", [False, True])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_type_dtype_and_unit_length(tiny_model, cloud, as_tensor, dtype):
    points = cloud.astype(dtype)
    points = torch.from_numpy(points) if as_tensor else points
    normals = estimate_normals(points, model=tiny_model, progress=False)
    assert type(normals) is type(points) and normals.dtype == points.dtype
    assert normals.shape == (600, 3)
    np.testing.assert_allclose(
        np.linalg.norm(np.asarray(normals, dtype=np.float64), axis=1), 1, atol=1e-6
    )


def test_indices_select_rows(tiny_model, cloud):
    full = estimate_normals(cloud, model=tiny_model, progress=False)
    indices = np.array([5, 0, 599, 5])
    np.testing.assert_allclose(
        estimate_normals(cloud, indices, tiny_model, progress=False), full[indices], atol=1e-6
    )


def test_invariant_to_position_and_units(tiny_model, cloud):
    """Scan coordinates far from the origin, in other units: the same normals."""
    base = estimate_normals(cloud, model=tiny_model, progress=False)
    moved = estimate_normals(
        cloud * 1000.0 + np.array([4.2e5, -7e4, 3e3]), model=tiny_model, progress=False
    )
    assert angle_errors_deg(moved, base).max() < 0.05


def with_sampling(model: GraphFit, points: int, neighbors: int) -> GraphFit:
    """A copy of ``model`` trained, as far as inference knows, on ``points`` from ``neighbors``."""
    twin = copy.deepcopy(model)
    twin.patch_sampling = PatchSampling(points, neighbors)
    return twin


def test_model_changes_between_calls_are_seen(cloud):
    """Each call runs a copy of the model as it is: an in-place weight update (as an optimizer
    step makes), then a new state dict, are seen by the next call."""
    torch.manual_seed(0)
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=PatchSampling(32, 32)).eval()
    first = estimate_normals(cloud, model=model, progress=False)
    assert np.array_equal(estimate_normals(cloud, model=model, progress=False), first)
    with torch.no_grad():
        model.head[0][0].weight.mul_(-3.0)
    changed = estimate_normals(cloud, model=model, progress=False)
    fresh = GraphFit(model.config, patch_sampling=model.patch_sampling).eval()
    fresh.load_state_dict(model.state_dict())
    assert angle_errors_deg(changed, first).max() > 1.0
    assert np.array_equal(changed, estimate_normals(cloud, model=fresh, progress=False))
    torch.manual_seed(1)
    model.load_state_dict(GraphFit(model.config).state_dict())
    reloaded = estimate_normals(cloud, model=model, progress=False)
    assert angle_errors_deg(reloaded, changed).max() > 1.0


def test_invariant_to_batch_size_and_threads(tiny_model, cloud, thread_counts):
    reference = estimate_normals(cloud, model=tiny_model, batch_size=512, progress=False)
    small_batches = estimate_normals(cloud, model=tiny_model, batch_size=7, progress=False)
    assert angle_errors_deg(small_batches, reference).max() < 1e-3
    for threads in thread_counts:
        threaded = estimate_normals(cloud, model=tiny_model, num_threads=threads, progress=False)
        assert angle_errors_deg(threaded, reference).max() < 1e-3


def test_duplicates_and_planar_clouds_give_the_plane_normal(rng):
    """Every point twice, on the plane z = 0: the shipped model gives +-z (measured: RMSE 0.8
    degrees, 6.2 at worst, on the border where patches are one-sided; 0.7 and 6.8 on its own
    patches; earlier weights measured 0.26 to 0.5, and 1.0 to 5.4 at worst)."""
    plane = np.concatenate([rng.uniform(-1, 1, (600, 2)), np.zeros((600, 1))], 1)
    normals = estimate_normals(np.concatenate([plane, plane]), progress=False)
    errors = angle_errors_deg(normals, np.broadcast_to([0.0, 0.0, 1.0], normals.shape))
    assert np.sqrt(np.mean(errors**2)) < 1.5 and errors.max() < 8.0


@pytest.mark.parametrize("points", ["line", "one point"])
def test_clouds_without_a_normal_give_finite_unit_vectors(tiny_model, rng, points):
    """A line (or one point repeated) defines no normal: the documented behaviour is a finite
    unit vector, never NaN."""
    if points == "line":
        cloud = rng.uniform(-1, 1, (300, 1)) * np.array([0.3, -0.5, 0.8]) + 7.0
    else:
        cloud = np.full((300, 3), 2.5)
    normals = estimate_normals(cloud, model=tiny_model, progress=False)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)


def test_oriented_normals_point_outward_on_a_sphere(tiny_model, generator):
    points, outward = sphere_cloud(2000, generator)
    oriented = estimate_normals(points, model=tiny_model, orient="mst", progress=False)
    unoriented = estimate_normals(points, model=tiny_model, progress=False)
    agreement = (oriented * outward).sum(1)
    # The same lines as the unoriented estimate, and consistently signed: an untrained model's
    # normals are poor, so the bound is on the majority, not on every point.
    torch.testing.assert_close(oriented.abs(), unoriented.abs())
    assert (agreement > 0).float().mean() > 0.9
    toward_center = estimate_normals(
        points, model=tiny_model, orient="viewpoint", viewpoint=[0.0, 0.0, 0.0], progress=False
    )
    assert ((toward_center * points).sum(1) <= 0).all()


def test_empty_cloud(tiny_model):
    assert estimate_normals(np.zeros((0, 3)), model=tiny_model).shape == (0, 3)


@pytest.mark.parametrize(
    "points,kwargs,error,message",
    [
        (
            np.zeros((50, 3), dtype=bool),
            {},
            TypeError,
            r"expected points of a real dtype \(float or integer\), got bool",
        ),
        (
            torch.zeros(50, 3, dtype=torch.complex64),
            {},
            TypeError,
            r"expected points of a real dtype \(float or integer\), got torch.complex64",
        ),
        (
            [[0.0, 0.0, 0.0], [0.0]],
            {},
            TypeError,
            r"expected points as an \(N, 3\) array-like or a point container, got list",
        ),
        (np.zeros((50, 2)), {}, ValueError, r"expected points of shape \(N, 3\), got \(50, 2\)"),
        (
            np.full((50, 3), math.nan),
            {},
            ValueError,
            r"expected finite points, got \[nan, nan, nan\] at row 0",
        ),
        (
            np.zeros((11, 3)),
            {},
            ValueError,
            r"expected at least 12 points \(the fewest points the model runs on\), got 11",
        ),
        (
            np.zeros((50, 3)),
            {"indices": np.zeros((2, 2), dtype=int)},
            ValueError,
            r"expected indices as a 1-D integer array or a boolean mask, got shape \(2, 2\)",
        ),
        (
            np.zeros((50, 3)),
            {"indices": np.array([0.5])},
            ValueError,
            r"expected indices as a 1-D integer array or a boolean mask, got shape \(1,\) and dtype float64",
        ),
        (
            np.zeros((50, 3)),
            {"indices": np.array([50])},
            ValueError,
            r"expected indices in \[0, 50\), got 50",
        ),
        (
            np.zeros((50, 3)),
            {"indices": np.array([-1])},
            ValueError,
            r"expected indices in \[0, 50\), got -1",
        ),
        (np.zeros((50, 3)), {"batch_size": 0}, ValueError, "expected batch_size >= 1, got 0"),
        (
            np.zeros((50, 3)),
            {"points_per_pass": 0},
            ValueError,
            r"expected points_per_pass in \[1, 32\] \(the model's patch\), got 0",
        ),
        (
            np.zeros((50, 3)),
            {"points_per_pass": 33},
            ValueError,
            r"expected points_per_pass in \[1, 32\] \(the model's patch\), got 33",
        ),
        (
            np.zeros((50, 3)),
            {"precision": "float16"},
            ValueError,
            r"expected precision in \('auto', 'float32', 'bfloat16'\), got 'float16'",
        ),
        (np.zeros((50, 3)), {"num_threads": 0}, ValueError, "expected num_threads >= 1, got 0"),
        (
            np.zeros((50, 3)),
            {"patch_neighbors": "wide"},
            ValueError,
            r"expected patch_neighbors in \('auto', 'model'\) or an int, got 'wide'",
        ),
        (
            np.zeros((50, 3)),
            {"patch_neighbors": 40.0},
            TypeError,
            r"expected patch_neighbors in \('auto', 'model'\) or an int, got 40.0",
        ),
        (
            np.zeros((50, 3)),
            {"patch_neighbors": 11},
            ValueError,
            r"expected patch_neighbors >= 12 \(the fewest points the model runs on: its k1 and its jet's coefficients\), got 11",
        ),
        (
            np.zeros((50, 3)),
            {"patch_neighbors": 60},
            ValueError,
            r"expected at least 60 points \(patch_neighbors = 60\), got 50",
        ),
        (
            np.zeros((50, 3)),
            {"orient": "outward"},
            ValueError,
            r"expected orient None or one of \('viewpoint', 'direction', 'mst'\), got 'outward'",
        ),
    ],
)
def test_errors(tiny_model, points, kwargs, error, message):
    with pytest.raises(error, match="graphfit.estimate_normals: " + message):
        estimate_normals(points, model=tiny_model, progress=False, **kwargs)


def test_patch_neighbors_is_the_support_of_the_patches(tiny_model, cloud):
    """An int K runs the model as if it had been trained on patches from K neighbours, and
    "model" on those it was trained with; the weights are the same."""
    widened = with_sampling(tiny_model, 32, 48)
    expected = estimate_normals(cloud, model=widened, progress=False, patch_neighbors="model")
    normals = estimate_normals(cloud, model=tiny_model, progress=False, patch_neighbors=48)
    assert angle_errors_deg(normals, expected).max() < 1e-3
    narrow = estimate_normals(cloud, model=tiny_model, progress=False, patch_neighbors="model")
    assert angle_errors_deg(narrow, expected).max() > 1  # the support matters


def test_auto_sampling_on_a_clean_cloud_is_the_small_patch(tiny_model, cloud):
    """A clean sphere: "auto" runs the weights on 3P/4 = 24 points from 24 neighbours, whatever
    K the model was trained with, and so needs only P points."""
    widened = with_sampling(tiny_model, 32, 48)
    small = with_sampling(tiny_model, 24, 24)
    expected = estimate_normals(cloud, model=small, progress=False, patch_neighbors="model")
    automatic = estimate_normals(cloud, model=widened, progress=False)
    assert angle_errors_deg(automatic, expected).max() < 1e-3
    few = estimate_normals(cloud[:40], model=widened, progress=False)
    np.testing.assert_allclose(np.linalg.norm(few, axis=1), 1, atol=1e-6)
    with pytest.raises(ValueError, match=r"expected at least 48 points .*, got 40"):
        estimate_normals(cloud[:40], model=widened, progress=False, patch_neighbors="model")


def test_patch_sampling_tells_the_patches_of_a_call(tiny_model, cloud):
    """What estimate_normals would use, with its errors."""
    widened = with_sampling(tiny_model, 32, 48)
    assert patch_sampling(cloud, model=widened) == (24, 24)
    assert patch_sampling(cloud, model=widened, patch_neighbors="model") == (32, 48)
    assert patch_sampling(cloud, model=widened, patch_neighbors=np.int64(100)) == (32, 100)
    with pytest.raises(
        ValueError,
        match=r"graphfit.patch_sampling: expected at least 48 points \(the patch size of the model",
    ):
        patch_sampling(cloud[:40], model=widened, patch_neighbors="model")
    assert patch_sampling(cloud, model=widened, return_curvatures=True) == (32, 32)
    with pytest.raises(TypeError, match="graphfit.patch_sampling: expected patch_neighbors in"):
        patch_sampling(cloud, model=widened, patch_neighbors=48.0)


def test_an_explicit_patch_sampling_is_the_automatic_choice_made_elsewhere(tiny_model, cloud):
    """The pair patch_sampling returns, passed back: the same normals as "auto" on the cloud it
    was chosen from, and the same patches on any other cloud (a tile of a bigger one)."""
    widened = with_sampling(tiny_model, 32, 48)
    chosen = patch_sampling(cloud, model=widened)
    automatic = estimate_normals(cloud, model=widened, progress=False)
    explicit = estimate_normals(cloud, model=widened, progress=False, patch_neighbors=chosen)
    assert angle_errors_deg(explicit, automatic).max() < 1e-4
    wide = PatchSampling(16, 48)
    assert patch_sampling(cloud, model=widened, patch_neighbors=wide) == wide
    with pytest.raises(ValueError, match=r"expected at least 48 points \(patch_neighbors = "):
        estimate_normals(cloud[:40], model=widened, progress=False, patch_neighbors=wide)
    for bad in (PatchSampling(8, 8), PatchSampling(32, 16)):
        with pytest.raises(
            ValueError,
            match=r"graphfit.estimate_normals: expected patch_neighbors as PatchSampling\(P, K\) "
            rf"with the model's k1 = 12 <= P <= K, got PatchSampling\(points_per_patch={bad[0]}",
        ):
            estimate_normals(cloud, model=widened, progress=False, patch_neighbors=bad)


def test_points_per_pass_is_bounded_by_the_models_k_and_capped_by_the_calls(tiny_model, cloud):
    """A model of P = 32 from K = 48: up to 48 points per pass are accepted; on a clean cloud
    "auto" makes 24-neighbour patches, so 40 per pass serve as 24 do."""
    widened = with_sampling(tiny_model, 32, 48)
    with pytest.raises(ValueError, match=r"expected points_per_pass in \[1, 48\] .*, got 49"):
        estimate_normals(cloud, model=widened, progress=False, points_per_pass=49)
    capped = estimate_normals(cloud, model=widened, progress=False, points_per_pass=40)
    twenty_four = estimate_normals(cloud, model=widened, progress=False, points_per_pass=24)
    np.testing.assert_array_equal(capped, twenty_four)
    one = estimate_normals(cloud, model=widened, progress=False)
    assert angle_errors_deg(capped, one).max() > 1  # the passes were shared


def test_support_passes_average_the_interleaved_patches(tiny_model, cloud):
    """16 points from 48 neighbours: "all" is the sign-aligned mean of the network's normals on
    the three interleaved patches (computed here by hand), 1 the first patch alone; more than
    K // P passes are capped at it."""
    sampling = PatchSampling(16, 48)
    indices = np.arange(0, 600, 7)
    normals = {
        passes: estimate_normals(
            cloud,
            indices,
            tiny_model,
            progress=False,
            patch_neighbors=sampling,
            support_passes=passes,
            precision="float32",
        )
        for passes in (1, 2, "all", 10)
    }
    np.testing.assert_array_equal(normals[10], normals["all"])
    normalised, _ = normalise_cloud(cloud)
    tree = KDTree(torch.from_numpy(normalised).float())
    network = tiny_model.for_inference()
    with torch.no_grad():
        every = interleaved_patches(tree, torch.from_numpy(indices), *sampling, 3)
        each = [to_world_frame(network(p.points).normal, p.rotation).double() for p in every]
    total = each[0]
    for more in each[1:]:
        total = total + torch.where((more * total).sum(-1, keepdim=True) < 0, -more, more)
    assert angle_errors_deg(normals[1], each[0]).max() < 1e-3
    assert angle_errors_deg(normals["all"], total).max() < 1e-3
    assert angle_errors_deg(normals[2], normals["all"]).max() > 0.1  # the passes differ
    assert angle_errors_deg(normals[2], normals[1]).max() > 0.1


def test_support_passes_average_curvatures_and_serve_shared_passes(tiny_model, cloud, monkeypatch):
    """Three passes: the curvatures are the mean of each pass's own (each computed alone, by
    letting a one-pass call see only that pass's patch), flipped with a normal that points the
    other way; with points_per_pass = 4 the centres keep the normals of one pass per point."""
    sampling = PatchSampling(16, 48)
    options = {"patch_neighbors": sampling, "precision": "float32", "progress": False}
    normals, curvatures = estimate_normals(
        cloud, model=tiny_model, return_curvatures=True, **options
    )
    alone = []
    for shift in range(3):
        monkeypatch.setattr(
            network_passes,
            "interleaved_patches",
            lambda tree, centres, p, k, passes, s=shift: [
                interleaved_patches(tree, centres, p, k, s + 1)[s]
            ],
        )
        alone.append(
            estimate_normals(
                cloud, model=tiny_model, return_curvatures=True, support_passes=1, **options
            )
        )
    monkeypatch.undo()
    total, summed = map(torch.from_numpy, alone[0])
    for more_normals, more_curvatures in alone[1:]:
        flipped = torch.from_numpy((more_normals * total.numpy()).sum(1, keepdims=True) < 0)
        total = total + torch.where(flipped, -1.0, 1.0) * torch.from_numpy(more_normals)
        more = torch.from_numpy(more_curvatures)
        summed = summed + torch.where(flipped, -more.flip(-1), more)
    assert angle_errors_deg(normals, total).max() < 1e-3
    np.testing.assert_allclose(curvatures, (summed / 3).numpy(), rtol=1e-4, atol=1e-6)
    single = estimate_normals(cloud, model=tiny_model, **options)
    shared = estimate_normals(cloud, model=tiny_model, points_per_pass=4, **options)
    tree = KDTree(torch.from_numpy(cloud - cloud.mean(0)).float())
    centres = cover_queries(tree, 600, torch.arange(600), 4)[:, 0].numpy()
    assert angle_errors_deg(shared[centres], single[centres]).max() < 0.01


def test_support_passes_need_two_p_neighbours(tiny_model, cloud):
    """32 points from 48 (K < 2P): one pass, whatever support_passes says."""
    sampling = PatchSampling(32, 48)
    one, every = (
        estimate_normals(
            cloud, model=tiny_model, progress=False, patch_neighbors=sampling, support_passes=n
        )
        for n in (1, "all")
    )
    np.testing.assert_array_equal(one, every)


@pytest.mark.parametrize("points_per_pass", [1, 4])
def test_four_frame_flips_make_the_estimates_independent_of_the_frame_sign_convention(
    tiny_model, cloud, points_per_pass
):
    """Half a turn about z changes the signs the patch frames get (their largest component
    positive). With all four frame flips the network sees the same four patches either way, so
    normals and curvatures turn with the cloud to rounding, at the centres and at the points a
    centre serves; with one or two they do not (the network is not invariant to the flips).
    One flip is the default."""
    turn = np.diag([-1.0, -1.0, 1.0])
    options = {"progress": False, "precision": "float32", "return_curvatures": True}
    options["points_per_pass"] = points_per_pass
    worst = {}
    for flips in (1, 2, 4):
        normals, curvatures = estimate_normals(
            cloud, None, tiny_model, frame_flips=flips, **options
        )
        turned, turned_curvatures = estimate_normals(
            cloud @ turn, None, tiny_model, frame_flips=flips, **options
        )
        flipped = ((normals @ turn) * turned).sum(1, keepdims=True) < 0  # unoriented normals
        expected = np.where(flipped, -curvatures[:, ::-1], curvatures)
        worst[flips] = (
            angle_errors_deg(normals @ turn, turned).max(),
            np.abs(turned_curvatures - expected).max(),
        )
        if flips == 1:
            default = estimate_normals(cloud, None, tiny_model, **options)
            np.testing.assert_array_equal(default[0], normals)
    assert worst[4][0] < 1e-3 and worst[4][1] < 1e-3 * np.abs(curvatures).max()
    assert worst[1][0] > 1 and worst[2][0] > 0.1


def test_frame_flips_average_their_curvatures(tiny_model, cloud, monkeypatch):
    """Four flips that are all the frame itself give one flip's normals and curvatures: the
    average divides by the flips it summed."""
    options = {"progress": False, "precision": "float32", "return_curvatures": True}
    one = estimate_normals(cloud, None, tiny_model, points_per_pass=4, **options)
    monkeypatch.setattr(network_passes, "FRAME_FLIPS", ((1.0, 1.0, 1.0),) * 4)
    same = estimate_normals(cloud, None, tiny_model, points_per_pass=4, frame_flips=4, **options)
    assert angle_errors_deg(one[0], same[0]).max() < 1e-3
    np.testing.assert_allclose(same[1], one[1], rtol=1e-5, atol=1e-6)
    assert np.abs(one[1]).max() > 0.1  # curvatures to compare


def test_frame_flips_turn_each_normal_back_before_averaging(tiny_model, cloud):
    """Two flips: the sign-aligned mean of the network's normal on each patch and on the patch
    with its y and z axes negated (that normal negated in y and z again), computed here by hand."""
    indices = np.arange(0, 600, 9)
    sampling = PatchSampling(32, 32)
    two = estimate_normals(
        cloud, indices, tiny_model, progress=False, precision="float32", frame_flips=2,
        patch_neighbors=sampling,
    )  # fmt: skip
    normalised, _ = normalise_cloud(cloud)
    tree = KDTree(torch.from_numpy(normalised).float())
    network = tiny_model.for_inference()
    flip = torch.tensor(FRAME_FLIPS[1])
    with torch.no_grad():
        patches = interleaved_patches(tree, torch.from_numpy(indices), *sampling, 1)[0]
        first = network(patches.points).normal
        second = network(patches.points * flip).normal * flip
    total = first + torch.where((first * second).sum(-1, keepdim=True) < 0, -second, second)
    assert FRAME_FLIPS[1] == (1.0, -1.0, -1.0)
    assert angle_errors_deg(two, to_world_frame(total, patches.rotation).double()).max() < 1e-3
    one = estimate_normals(cloud, indices, tiny_model, progress=False, patch_neighbors=sampling)
    assert angle_errors_deg(two, one).max() > 0.1


def test_aligned_sums_flip_the_curvatures_with_their_normal():
    """A pass whose normal points the other way counts with the sign of the sum: its normal
    negated, its curvatures negated and swapped (k1 >= k2 stays true)."""
    normal_sum = torch.tensor([[0.0, 0.0, 1.0]])
    curvature_sum = torch.tensor([[0.5, 0.25]])
    normals = torch.tensor([[0.6, 0.0, -0.8]])
    total, curvatures = add_aligned(normal_sum, curvature_sum, normals, torch.tensor([[1.0, -2.0]]))
    torch.testing.assert_close(total, torch.tensor([[-0.6, 0.0, 1.8]]))
    torch.testing.assert_close(curvatures, torch.tensor([[2.5, -0.75]]))
    same, kept = add_aligned(normal_sum, curvature_sum, -normals, torch.tensor([[1.0, -2.0]]))
    torch.testing.assert_close(same, torch.tensor([[-0.6, 0.0, 1.8]]))
    torch.testing.assert_close(kept, torch.tensor([[1.5, -1.75]]))
    assert add_aligned(normal_sum, None, normals, None)[1] is None


# The shipped model on a noisy sphere it never saw: RMSE bound in degrees (measured 1.08 with
# the automatic patches, 128 points from 128 neighbours; 1.18 on its own 128 from 160).
PRETRAINED_SPHERE_RMSE_DEG = 6.0


def test_pretrained_model_on_a_noisy_sphere(generator):
    points, truth = sphere_cloud(20_000, generator)
    noisy = points + 0.005 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    indices = torch.arange(0, 20_000, 10)
    normals = estimate_normals(noisy, indices, load_pretrained(), progress=False)
    assert rmse_deg(normals, truth[indices]) < PRETRAINED_SPHERE_RMSE_DEG


# The network was trained for normals, not curvature: its jets come out flatter than a sphere
# (measured on such a cloud, which with return_curvatures keeps 128-point patches: ||k r| - 1|
# 0.252 on average, 0.369 at worst with the weights of campaign step 73,710; 0.134 and 0.232 with
# those of step 31,590, shipped before them: longer training flattened the jets further).
CURVATURE_MEAN_TOLERANCE = 0.3
CURVATURE_MAX_TOLERANCE = 0.45


def test_pretrained_curvatures_on_a_sphere(generator):
    """Radius 3, shifted. Normals turned inward (viewpoint at the centre): both curvatures near
    +1/3. Unoriented: each sign follows its normal (the sphere bends away from an outward one),
    and the two results are the same up to those flips."""
    radius, centre = 3.0, 10.0
    points, truth = sphere_cloud(40_000, generator, radius=radius)
    points = points + centre
    indices = torch.arange(0, 40_000, 200)
    inward, curvatures = estimate_normals(
        points,
        indices,
        orient="viewpoint",
        viewpoint=(centre,) * 3,
        progress=False,
        return_curvatures=True,
    )
    assert (inward * truth[indices]).sum(-1).max() < -0.9
    assert curvatures.shape == (200, 2) and curvatures.dtype == points.dtype
    relative_error = curvatures * radius - 1
    assert relative_error.abs().mean() < CURVATURE_MEAN_TOLERANCE
    assert relative_error.abs().max() < CURVATURE_MAX_TOLERANCE
    normals, unoriented = estimate_normals(points, indices, progress=False, return_curvatures=True)
    outward = (normals * truth[indices]).sum(-1) > 0
    assert 0 < outward.sum() < 200  # both signs occur
    expected = torch.where(outward[:, None], -curvatures.flip(-1), curvatures)
    torch.testing.assert_close(unoriented, expected)


# bfloat16 products in the network: measured 0.02-0.03 degrees mean, 0.1-0.13 max on a scan-like
# cloud.
BFLOAT16_MAX_DEG = 0.5


def test_bfloat16_precision_stays_close_to_float32(generator):
    points, _ = sphere_cloud(20_000, generator)
    indices = torch.arange(0, 20_000, 100)
    exact = estimate_normals(points, indices, progress=False, precision="float32")
    reduced = estimate_normals(points, indices, progress=False, precision="bfloat16")
    assert reduced.dtype == points.dtype
    difference = angle_errors_deg(reduced, exact)
    assert 0 < difference.max() < BFLOAT16_MAX_DEG  # different arithmetic, nearly the same normals


# The precision issue's bound: the RMSE under bfloat16 within 0.1 degrees of float32's.
BFLOAT16_RMSE_MARGIN_DEG = 0.1


@pytest.mark.skipif(
    not native_bfloat16(), reason="this CPU has no native bfloat16 (AMX or AVX-512 BF16)"
)
def test_auto_precision_is_bfloat16_with_float32_accuracy():
    """On a CPU with native bfloat16 the default runs the network in bfloat16: on the demo
    cloud (noisy, the shipped model, 1,000 evaluation points) its RMSE against the ground truth
    stays within 0.1 degrees of float32's (measured: 11.010 against 11.004)."""
    cloud = load_demo_cloud()
    indices = cloud.eval_indices[:1000]
    truth = torch.from_numpy(cloud.normals[indices]).double()
    rmse = {}
    for precision in ("auto", "float32"):
        normals = estimate_normals(cloud.points, indices, progress=False, precision=precision)
        rmse[precision] = rmse_deg(torch.from_numpy(normals).double(), truth)
    assert abs(rmse["auto"] - rmse["float32"]) < BFLOAT16_RMSE_MARGIN_DEG


@pytest.mark.parametrize("indices", [None, np.arange(0, 600, 3)])
def test_cover_serves_every_query_once_from_a_near_centre(cloud, indices):
    """Each requested point is in exactly one pass, among the 6 nearest neighbours of that
    pass's centre (itself first), and there are far fewer passes than points."""
    queries = torch.arange(600) if indices is None else torch.from_numpy(indices)
    tree = KDTree(torch.from_numpy(cloud).float())
    rows = cover_queries(tree, 600, queries, 6)
    served = rows[rows >= 0]
    assert torch.equal(served.sort().values, torch.arange(len(queries)))
    nearest = tree.extract_patches(queries[rows[:, 0]], 6).idx
    for row, neighbours in zip(rows, nearest, strict=True):
        members = queries[row[row >= 0]]
        assert members[0] == neighbours[0] and set(members.tolist()) <= set(neighbours.tolist())
    assert len(rows) < (0.5 if indices is None else 0.9) * len(queries)


def test_points_per_pass_keeps_the_centres_and_batch_independence(tiny_model, cloud):
    """The centres' normals are those of one pass per point; the others come from their
    centre's jet (unit vectors; their accuracy is bounded with the shipped model below); the
    batch size changes nothing."""
    single = estimate_normals(cloud, model=tiny_model, progress=False)
    shared = estimate_normals(cloud, model=tiny_model, progress=False, points_per_pass=4)
    in_batches = estimate_normals(
        cloud, model=tiny_model, progress=False, points_per_pass=4, batch_size=7
    )
    np.testing.assert_allclose(shared, in_batches, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(shared, axis=1), 1, atol=1e-5)
    tree = KDTree(torch.from_numpy(cloud - cloud.mean(0)).float())
    centres = cover_queries(tree, 600, torch.arange(600), 4)[:, 0].numpy()
    alignment = np.abs(np.einsum("ij,ij->i", single[centres], shared[centres]))
    assert alignment.min() > np.cos(np.radians(0.01))


# One pass per 8 points on the shipped model, on a sparse sphere with a little noise, which reads
# as clean (0.015) and so gets the clean band's 96-point patches: measured 5.01 deg RMSE against
# 4.99 for one pass per point. This sparse, strongly curved cloud is where the clean band's 96
# points (calibrated on the training meshes' 100,000-point clouds) do worse than the 64 of before
# 2026-12-25 (2.96 for one pass per point, 3.45 for one per 8; graphfit/pretrained/README.md).
SHARED_PASS_RMSE_DEG = 6.0
# What sharing a pass may cost over one pass per point, in degrees RMSE.
SHARED_PASS_COST_DEG = 0.5


def test_pretrained_points_per_pass_on_a_noisy_sphere(generator):
    points, truth = sphere_cloud(4000, generator)
    noisy = points + 0.003 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    shared = rmse_deg(estimate_normals(noisy, progress=False, points_per_pass=8), truth)
    single = rmse_deg(estimate_normals(noisy, progress=False), truth)
    assert shared < SHARED_PASS_RMSE_DEG
    assert shared < single + SHARED_PASS_COST_DEG


def test_a_model_without_its_sampling_needs_an_explicit_one(cloud):
    """A model built here, not loaded: "auto", "model" and an int need its own P, and say so;
    an explicit PatchSampling runs it, bounded by that K."""
    torch.manual_seed(0)
    bare = GraphFit(GraphFitConfig.tiny()).eval()
    for choice in ("auto", "model", 40):
        with pytest.raises(
            ValueError,
            match=r"graphfit.estimate_normals: expected a model with the patch sampling it was "
            r"trained with \(model.patch_sampling = PatchSampling\(P, K\), .*\), got "
            r"model.patch_sampling=None",
        ):
            estimate_normals(cloud, model=bare, progress=False, patch_neighbors=choice)
    explicit = estimate_normals(
        cloud, model=bare, progress=False, patch_neighbors=PatchSampling(32, 32)
    )
    bare.patch_sampling = PatchSampling(32, 32)
    assert np.array_equal(explicit, estimate_normals(cloud, model=bare, progress=False,
                                                     patch_neighbors="model"))  # fmt: skip
    bare.patch_sampling = None
    with pytest.raises(ValueError, match=r"expected points_per_pass in \[1, 32\] .*, got 33"):
        estimate_normals(
            cloud, model=bare, progress=False, patch_neighbors=PatchSampling(32, 32),
            points_per_pass=33,
        )  # fmt: skip


def test_a_missing_shipped_checkpoint_is_named(tmp_path, monkeypatch):
    """An installation without the package's weights (a broken copy, a stripped wheel)."""
    missing = tmp_path / "graphfit_small.pt"
    monkeypatch.setattr(inference, "pretrained_path", lambda: missing)
    inference._cached_pretrained.cache_clear()
    try:
        with pytest.raises(
            FileNotFoundError,
            match=r"graphfit.load_pretrained: the shipped checkpoint .*graphfit_small\.pt is "
            "missing from this installation",
        ):
            load_pretrained()
    finally:
        inference._cached_pretrained.cache_clear()  # the real weights again for later tests
