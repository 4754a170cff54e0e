"""graphfit.evaluation: the PCPNet protocol end to end on analytic shapes, the best-classical
selection on constructed numbers, the JSON round trip, the table, and every error message."""

import json
import re

import numpy as np
import pytest
import torch

from graphfit.data import interleaved_patches, to_world_frame
from graphfit.data.meshes import SETTINGS
from graphfit.data.pcpnet import read_shape, write_shape, write_shape_list
from graphfit.evaluation import (
    AVERAGE,
    DEFAULT_BATCH_SIZE,
    MODEL_KEY,
    PATCH_JET_KEY,
    EvaluationReport,
    Scores,
    ShapeResult,
    classical_key,
    evaluate,
    setting_of_shape,
)
from graphfit.inference import estimate_normals
from graphfit.inputs import normalise_cloud
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling
from graphfit.ops import KDTree, jet_fit

SEED = 0
# The patches of configs/tiny.toml, the tiny models' own here: 32 points from 32 neighbours.
TINY_SAMPLING = PatchSampling(32, 32)
CLOUD_POINTS = 5000
EVAL_POINTS = 300
# sigma of noise_med: 0.6% of the bounding-box diagonal of the unit sphere (2 sqrt(3)).
NOISE_MED_SIGMA = 0.006 * 2 * np.sqrt(3)
ELLIPSOID_AXES = np.array([1.0, 0.8, 0.6])
# Jets on these clean, smooth shapes are exact to well under this (measured < 0.02 degrees).
CLEAN_BEST_BOUND_DEG = 0.1


def sphere_and_ellipsoid(rng):
    """{stem: (points, exact normals)}: a unit sphere and an ellipsoid, CLOUD_POINTS each."""
    directions = rng.normal(size=(CLOUD_POINTS, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    ellipsoid = directions * ELLIPSOID_AXES
    return {
        "sphere": (directions, directions.copy()),
        "ellipsoid": (ellipsoid, ellipsoid / ELLIPSOID_AXES**2),  # gradient of the implicit
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Four shapes (sphere and ellipsoid, settings clean and noise_med) with a list file."""
    rng = np.random.default_rng(SEED)
    root = tmp_path_factory.mktemp("pcpnet")
    names = []
    for stem, (points, normals) in sphere_and_ellipsoid(rng).items():
        indices = rng.choice(CLOUD_POINTS, size=EVAL_POINTS, replace=False)
        noisy = points + NOISE_MED_SIGMA * rng.normal(size=points.shape)
        for setting, cloud in (("clean", points), ("noise_med", noisy)):
            write_shape(root, f"{stem}_{setting}", cloud, normals, eval_indices=indices)
            names.append(f"{stem}_{setting}")
    write_shape_list(root / "all.txt", names)
    return root, names


@pytest.fixture(scope="module")
def classical_report(dataset):
    root, _ = dataset
    return evaluate(root, root / "all.txt", progress=False)


def test_classical_report_follows_the_protocol(classical_report):
    report = classical_report
    assert report.settings == ("clean", "noise_med")
    assert [s.name for s in report.shapes] == [
        "sphere_clean",
        "sphere_noise_med",
        "ellipsoid_clean",
        "ellipsoid_noise_med",
    ]
    assert all(s.eval_points == EVAL_POINTS for s in report.shapes)
    assert MODEL_KEY not in report.keys and len(report.keys) == 15
    for key in report.keys:  # per setting: mean over its shapes; headline: mean over settings
        per_setting = report.setting_scores(key)
        for setting in report.settings:
            values = [s.scores[key].rmse for s in report.shapes if s.setting == setting]
            assert per_setting[setting].rmse == pytest.approx(np.mean(values))
        headline = np.mean([per_setting[s].rmse for s in report.settings])
        assert report.average(key).rmse == pytest.approx(headline)
    best = report.best_classical()
    for setting in report.settings:  # the selection is the argmin over every (method, k)
        rmse = {key: report.setting_scores(key)[setting].rmse for key in report.keys}
        assert classical_key(best[setting].method, best[setting].k) == min(rmse, key=rmse.get)
        assert best[setting].scores.rmse == min(rmse.values())
    assert best["clean"].scores.rmse < CLEAN_BEST_BOUND_DEG
    assert best["clean"].method != "pca"
    assert best["noise_med"].scores.rmse > 10 * best["clean"].scores.rmse
    assert best["noise_med"].k > best["clean"].k  # noise needs larger neighbourhoods
    assert set(report.shapes[0].seconds) == {"classical"}
    with pytest.raises(
        ValueError,
        match=r"needs both a model and classical methods, got has_model=False and methods=\(.*\)",
    ):
        report.model_improvement()


def test_errors_grow_with_noise_for_every_method(classical_report):
    for key in classical_report.keys:
        scores = classical_report.setting_scores(key)
        assert scores["noise_med"].rmse > scores["clean"].rmse
        assert scores["noise_med"].pgp5 <= scores["clean"].pgp5


def test_all_points_are_evaluated_without_a_pidx_file(tmp_path, rng):
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    write_shape(tmp_path, "ball_clean", points[:600], normals[:600])
    report = evaluate(tmp_path, ["ball_clean"], ks=(16,), methods=("pca",), progress=False)
    assert report.shapes[0].eval_points == 600


def test_untrained_tiny_model_runs_end_to_end(tmp_path, rng, capsys):
    points, normals = sphere_and_ellipsoid(rng)["ellipsoid"]
    indices = rng.choice(CLOUD_POINTS, size=64, replace=False)
    write_shape(tmp_path, "egg_clean", points, normals, eval_indices=indices)
    write_shape(tmp_path, "egg_noise_med", points, normals, eval_indices=indices)
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING).train()
    report = evaluate(
        tmp_path, ["egg_clean", "egg_noise_med"], model=model, ks=(16, 32), batch_size=24
    )
    assert "evaluate" in capsys.readouterr().err  # the progress bar
    assert model.training  # the model's mode is left as it was
    for shape in report.shapes:
        # The model's scores are those of its normals, as estimate_normals gives them.
        stored = read_shape(tmp_path, shape.name)
        estimate = estimate_normals(stored.points, indices, model, batch_size=24, progress=False)
        expected = Scores.of(estimate, stored.normals[indices])
        assert shape.scores[MODEL_KEY].rmse == pytest.approx(expected.rmse)
        assert shape.scores[MODEL_KEY].pgp10 == pytest.approx(expected.pgp10)
        assert MODEL_KEY in shape.seconds
    improvement = report.model_improvement()
    assert set(improvement) == {"clean", "noise_med", AVERAGE}
    assert all(np.isfinite(value) for value in improvement.values())
    assert "model vs best (%)" in report.format_table()


def test_model_only_evaluation(tmp_path, rng):
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    write_shape(tmp_path, "ball_clean", points, normals, eval_indices=np.arange(16))
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING)
    report = evaluate(tmp_path, ["ball_clean"], model=model, classical=False, progress=False)
    assert report.keys == (MODEL_KEY, PATCH_JET_KEY) and report.ks == () and report.methods == ()
    shape = read_shape(tmp_path, "ball_clean")
    estimate = estimate_normals(shape.points, np.arange(16), model, progress=False)
    expected = Scores.of(estimate, shape.normals[:16]).rmse
    assert report.average(MODEL_KEY).rmse == pytest.approx(expected)
    assert "best classical" not in report.format_table()


def test_unweighted_jet_on_the_model_patches(tmp_path, rng):
    """The row that separates the network's gain from its patch choice: an unweighted jet of the
    model's order on the model's own patches; on a clean sphere a cubic jet is nearly exact
    (measured: 0.004 degrees), whatever the untrained network does. It survives JSON, and a
    report written before the row existed still loads."""
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    write_shape(tmp_path, "ball_clean", points, normals, eval_indices=np.arange(64))
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING)
    report = evaluate(tmp_path, ["ball_clean"], model=model, classical=False, progress=False)
    assert report.has_patch_jet
    assert report.average(PATCH_JET_KEY).rmse < 0.05
    assert "jet, model's patches" in report.format_table()
    again = EvaluationReport.from_dict(report.to_dict())
    assert again.average(PATCH_JET_KEY) == report.average(PATCH_JET_KEY)
    old = report.to_dict()
    del old["has_patch_jet"]
    for shape in old["shapes"]:
        del shape["scores"][PATCH_JET_KEY]
    assert EvaluationReport.from_dict(old).keys == (MODEL_KEY,)


def test_patch_neighbors_reaches_the_model(tmp_path, rng):
    """The model's score at each support is that of estimate_normals with the same argument,
    and the support changes it."""
    points, normals = sphere_and_ellipsoid(rng)["ellipsoid"]
    indices = np.arange(0, CLOUD_POINTS, 50)
    write_shape(tmp_path, "egg_clean", points, normals, eval_indices=indices)
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING).eval()
    scores = {}
    for support in (32, 96):
        report = evaluate(
            tmp_path,
            ["egg_clean"],
            model=model,
            classical=False,
            progress=False,
            patch_neighbors=support,
        )
        estimate = estimate_normals(  # the same points and batches (bfloat16 rounds them)
            read_shape(tmp_path, "egg_clean").points, indices, model, progress=False,
            patch_neighbors=support, batch_size=DEFAULT_BATCH_SIZE,
        )  # fmt: skip
        scores[support] = report.average(MODEL_KEY).rmse
        assert scores[support] == pytest.approx(Scores.of(estimate, normals[indices]).rmse)
    assert abs(scores[32] - scores[96]) > 0.1


def noisy_ball(tmp_path, rng):
    """The sphere with medium noise written as shape "ball_noise_med" (every 50th point
    evaluated) and read back, its evaluation indices, and a random tiny model in eval mode."""
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    points = points + rng.normal(0, NOISE_MED_SIGMA, points.shape)
    indices = np.arange(0, CLOUD_POINTS, 50)
    write_shape(tmp_path, "ball_noise_med", points, normals, eval_indices=indices)
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING).eval()
    return read_shape(tmp_path, "ball_noise_med"), indices, model


def test_support_passes_reach_the_model_and_the_patch_jet(tmp_path, rng):
    """16 points from 48 neighbours on a noisy sphere: the model's score is that of
    estimate_normals with the same passes, and the unweighted jet is fitted to every point the
    passes weight: with three, the 46 nearest of the 48 neighbours (in their PCA frame), with
    one, the first patch's 16."""
    shape, indices, model = noisy_ball(tmp_path, rng)
    sampling = PatchSampling(16, 48)
    normalised, _ = normalise_cloud(shape.points.astype(np.float64))
    tree = KDTree(torch.from_numpy(normalised).float())
    whole = tree.extract_patches(torch.from_numpy(indices), 48)
    nearest = whole.patches[:, :46]
    uniform = jet_fit(nearest, nearest.new_ones(nearest.shape[:2]), 3).normal
    expected_jet = {"all": to_world_frame(uniform, whole.rotation).numpy()}
    first = interleaved_patches(tree, torch.from_numpy(indices), 16, 48, 1)[0].points
    uniform = jet_fit(first, first.new_ones(first.shape[:2]), 3).normal
    expected_jet[1] = to_world_frame(uniform, whole.rotation).numpy()
    for passes in ("all", 1):
        report = evaluate(
            tmp_path, ["ball_noise_med"], model=model, classical=False, progress=False,
            patch_neighbors=sampling, support_passes=passes,
        )  # fmt: skip
        estimate = estimate_normals(
            shape.points, indices, model, progress=False, patch_neighbors=sampling,
            support_passes=passes,
        )  # fmt: skip
        gt = shape.normals[indices]
        assert report.average(MODEL_KEY).rmse == pytest.approx(Scores.of(estimate, gt).rmse)
        jet = Scores.of(expected_jet[passes], gt).rmse
        assert report.average(PATCH_JET_KEY).rmse == pytest.approx(jet, abs=1e-3)
    assert Scores.of(expected_jet["all"], gt).rmse < Scores.of(expected_jet[1], gt).rmse


def test_frame_flips_reach_the_model_and_leave_the_patch_jet(tmp_path, rng):
    """The model's score with four frame flips is estimate_normals' with them, and differs from
    one flip's; the unweighted jet on the same points is the same either way."""
    shape, indices, model = noisy_ball(tmp_path, rng)
    options = {"model": model, "classical": False, "progress": False}
    reports = {
        flips: evaluate(tmp_path, ["ball_noise_med"], frame_flips=flips, **options)
        for flips in (1, 4)
    }
    estimate = estimate_normals(shape.points, indices, model, progress=False, frame_flips=4)
    model_rmse = {flips: report.average(MODEL_KEY).rmse for flips, report in reports.items()}
    assert model_rmse[4] == pytest.approx(Scores.of(estimate, shape.normals[indices]).rmse)
    assert abs(model_rmse[4] - model_rmse[1]) > 0.1
    jets = [report.average(PATCH_JET_KEY).rmse for report in reports.values()]
    assert jets[0] == jets[1]


# ------------------------------------------------------------------ constructed numbers
def shape(name, setting, rmse, model=None):
    """A ShapeResult whose classical (and model) RMSEs are given; PGPs derived from them."""
    scores = {key: Scores(value, 1 - value / 90, 1 - value / 180) for key, value in rmse.items()}
    if model is not None:
        scores[MODEL_KEY] = Scores(model, 1 - model / 90, 1 - model / 180)
    return ShapeResult(name, setting, 100, scores, {"classical": 0.5})


def constructed_report():
    """Methods pca, jet2 at k 16, 32, with ties between ks and between methods."""
    return EvaluationReport(
        shapes=(
            # clean: jet2@16 best; pca's best k is 32.
            shape(
                "a_clean", "clean", {"pca@16": 5, "pca@32": 4, "jet2@16": 3, "jet2@32": 3.5}, 2.1
            ),
            # noise_low, two shapes: means pca 10 and 10 (tie: k = 16), jet2 9 and 9 (k = 16).
            shape(
                "a_noise_low",
                "noise_low",
                {"pca@16": 10, "pca@32": 8, "jet2@16": 12, "jet2@32": 9},
                8,
            ),
            shape(
                "b_noise_low",
                "noise_low",
                {"pca@16": 10, "pca@32": 12, "jet2@16": 6, "jet2@32": 9},
                10,
            ),
            # gradient: pca@32 and jet2@16 tie at 6: the first method in order wins.
            shape(
                "a_gradient", "gradient", {"pca@16": 7, "pca@32": 6, "jet2@16": 6, "jet2@32": 8}, 3
            ),
        ),
        ks=(32, 16),
        methods=("pca", "jet2"),
        has_model=True,
    )


def test_best_selection_is_the_argmin_with_documented_ties():
    report = constructed_report()
    assert report.ks == (16, 32)
    assert report.settings == ("clean", "noise_low", "gradient")
    chosen = {s: (c.method, c.k, c.scores.rmse) for s, c in report.best_classical().items()}
    assert chosen == {
        "clean": ("jet2", 16, 3),
        "noise_low": ("jet2", 16, 9),
        "gradient": ("pca", 32, 6),
    }
    pca = {s: (c.k, c.scores.rmse) for s, c in report.best_k("pca").items()}
    assert pca == {"clean": (32, 4), "noise_low": (16, 10), "gradient": (32, 6)}
    jet2 = {s: (c.k, c.scores.rmse) for s, c in report.best_k("jet2").items()}
    assert jet2 == {"clean": (16, 3), "noise_low": (16, 9), "gradient": (16, 6)}
    assert report.mean_of_choices(report.best_classical()).rmse == pytest.approx(6.0)
    assert report.average(MODEL_KEY).rmse == pytest.approx((2.1 + 9 + 3) / 3)
    improvement = report.model_improvement()
    assert improvement["clean"] == pytest.approx(0.3)
    assert improvement["noise_low"] == pytest.approx(0.0)
    assert improvement["gradient"] == pytest.approx(0.5)
    assert improvement[AVERAGE] == pytest.approx(1 - 4.7 / 6)
    with pytest.raises(KeyError, match="no classical method 'jet3'"):
        report.best_k("jet3")
    with pytest.raises(KeyError, match="no scores for 'jet3@16'"):
        report.setting_scores("jet3@16")


def test_mean_of_no_scores_and_best_classical_of_no_methods_are_errors():
    with pytest.raises(
        ValueError, match=re.escape("Scores.mean: expected at least one Scores in items, got []")
    ):
        Scores.mean([])
    model_only = EvaluationReport((shape("a_clean", "clean", {}, 2.0),), (), (), True)
    assert model_only.average(MODEL_KEY).rmse == 2.0
    with pytest.raises(
        ValueError,
        match=re.escape(
            "EvaluationReport.best_classical: expected a report with classical methods, got "
            "methods=()"
        ),
    ):
        model_only.best_classical()


def test_zero_best_classical_rmse_has_no_improvement():
    report = EvaluationReport(
        (shape("p_clean", "clean", {"pca@16": 0.0}, 1.0),), (16,), ("pca",), True
    )
    assert report.model_improvement() == {"clean": None, AVERAGE: None}
    assert "n/a" in report.format_table()
    assert json.loads(json.dumps(report.to_dict()))[AVERAGE]["model_improvement"] is None


def test_json_round_trip(tmp_path, classical_report):
    for report in (constructed_report(), classical_report):
        path = tmp_path / "report.json"
        report.to_json(path)
        assert EvaluationReport.from_json(path) == report
    data = json.loads(path.read_text())  # plain JSON with the aggregates spelled out
    assert data["settings"] == ["clean", "noise_med"]
    assert set(data["per_setting"]["clean"]) == {"shapes", "scores", "best_k", "best_classical"}
    best = classical_report.best_classical()["noise_med"]
    assert data["per_setting"]["noise_med"]["best_classical"] == best.to_dict()
    assert data[AVERAGE]["scores"]["pca@64"]["rmse"] == classical_report.average("pca@64").rmse
    data = constructed_report().to_dict()
    assert data["per_setting"]["gradient"]["best_classical"]["method"] == "pca"
    assert data["per_setting"]["clean"]["model_improvement"] == pytest.approx(0.3)
    assert data[AVERAGE]["best_classical"]["rmse"] == pytest.approx(6.0)


def test_table_lists_every_setting_and_row():
    shapes = [
        shape(f"s_{setting}", setting, {"pca@16": 2.0 + i, "jet2@16": 1.5 + i}, 1.0 + i)
        for i, setting in enumerate(SETTINGS)
    ]
    table = EvaluationReport(tuple(shapes), (16,), ("pca", "jet2"), True).format_table()
    header = table.splitlines()[0].split()
    assert header == [*SETTINGS, AVERAGE]
    for label in ("model", "best classical", "pca (best k)", "jet2 (best k)", "model vs best (%)"):
        assert label in table
    for title in ("RMSE (degrees)", "PGP5 (%)", "PGP10 (%)", "chosen (method@k)"):
        assert title in table
    model_row = next(line for line in table.splitlines() if line.startswith("model "))
    assert model_row.split()[1:] == ["1.00", "2.00", "3.00", "4.00", "5.00", "6.00", "3.50"]
    assert "+33.3" in table  # clean: 1 - 1.0 / 1.5
    labels = ("", "shapes", "model", "best classical", "pca (best k)", "jet2 (best k)")
    rows = [line for line in table.splitlines() if line[:22].strip() in labels and line]
    assert len(rows) == 2 + 3 * 4 + 3  # header, shapes, 3 blocks of 4 rows, 3 chosen rows
    assert len({len(line) for line in rows}) == 1  # fixed width


@pytest.mark.parametrize(
    ("name", "setting"),
    [("bunny_noise_med", "noise_med"), ("a_b_clean", "clean"), ("x_striped", "striped")],
)
def test_setting_of_shape(name, setting):
    assert setting_of_shape(name) == setting


@pytest.mark.parametrize("name", ["bunny", "clean", "bunny_noise", "bunny-clean"])
def test_setting_of_shape_rejects_other_names(name):
    with pytest.raises(ValueError, match=f"cannot tell the setting of shape '{name}'"):
        setting_of_shape(name)


# ------------------------------------------------------------------ errors
@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (
            {"shape_list": ["sphere_clean", "nope_clean"]},
            FileNotFoundError,
            r"1 listed shape\(s\) have no .xyz file \(points\).*nope_clean",
        ),
        ({"shape_list": "missing.txt"}, FileNotFoundError, "shape list not found"),
        (
            {"shape_list": []},
            ValueError,
            "evaluate: expected at least one shape name in shape_list, got none",
        ),
        (
            {"shape_list": ["sphere_clean"] * 2},
            ValueError,
            "evaluate: expected each shape once in shape_list, got 'sphere_clean' twice",
        ),
        (
            {"shape_list": ["sphere clean"]},
            ValueError,
            "evaluate: invalid shape name 'sphere clean': expected a non-empty name without white "
            "space or path separators, in shape_list",
        ),
        ({"shape_list": ["sphere"]}, ValueError, "cannot tell the setting of shape 'sphere'"),
        ({"ks": (8,)}, ValueError, r"method 'jet3' needs k >= 10, got k=8"),
        (
            {"ks": (16, 6000)},
            ValueError,
            "'sphere_clean' has 5000 points, fewer than the 6000 neighbours of k=6000",
        ),
        ({"ks": ()}, ValueError, "at least one k"),
        ({"methods": ("pca", "nls")}, ValueError, "unknown method 'nls'"),
        ({"classical": False}, ValueError, "nothing to evaluate"),
        ({"model": "model.pt"}, TypeError, "expected model to be a graphfit GraphFit, got str"),
        ({"batch_size": 0}, ValueError, "evaluate: expected batch_size >= 1, got 0"),
        ({"batch_size": 2.5}, TypeError, "evaluate: expected batch_size as an int, got 2.5"),
        ({"max_eval_points": 0}, ValueError, "evaluate: expected max_eval_points >= 1, got 0"),
        (
            {"max_eval_points": "all"},
            TypeError,
            "evaluate: expected max_eval_points as an int, got 'all'",
        ),
        ({"setting_of": lambda name: AVERAGE}, ValueError, "expected a str other than 'average'"),
        (
            {
                "model": GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING),
                "patch_neighbors": "wide",
            },
            ValueError,
            r"evaluate: expected patch_neighbors in \('auto', 'model'\) or an int, got 'wide'",
        ),
        (
            {"patch_neighbors": 64},
            ValueError,
            "patch_neighbors=64 has no effect without a model",
        ),
        (
            {"support_passes": 1},
            ValueError,
            "support_passes=1 has no effect without a model",
        ),
        (
            {
                "model": GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING),
                "support_passes": "many",
            },
            ValueError,
            "evaluate: expected support_passes as 'all' or an int >= 1, got 'many'",
        ),
        (
            {"frame_flips": 4},
            ValueError,
            "frame_flips=4 has no effect without a model",
        ),
        (
            {
                "model": GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING),
                "frame_flips": 8,
            },
            ValueError,
            r"evaluate: expected frame_flips in \(1, 2, 4\), got 8",
        ),
    ],
)
def test_evaluate_error_messages(dataset, kwargs, error, message):
    root, _ = dataset
    arguments = {"shape_list": ["sphere_clean"], "progress": False, **kwargs}
    if arguments["shape_list"] == "missing.txt":
        arguments["shape_list"] = root / "missing.txt"
    with pytest.raises(error, match=message):
        evaluate(root, **arguments)


def test_max_eval_points_takes_the_first_evaluation_points(dataset):
    root, _ = dataset
    full = evaluate(root, ["sphere_clean"], ks=(16,), methods=("pca",), progress=False)
    subset = evaluate(
        root, ["sphere_clean"], ks=(16,), methods=("pca",), max_eval_points=7, progress=False
    )
    assert subset.shapes[0].eval_points == 7 < full.shapes[0].eval_points


def test_missing_ground_truth_is_reported_before_any_work(tmp_path, rng):
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    write_shape(tmp_path, "good_clean", points[:100], normals[:100])
    write_shape(tmp_path, "bare_clean", points[:100], None)
    with pytest.raises(FileNotFoundError, match=r"no .normals file \(ground-truth normals\)"):
        evaluate(tmp_path, ["good_clean", "bare_clean"], progress=False)


def test_a_shape_with_an_empty_evaluation_list_is_refused(tmp_path, rng):
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    write_shape(tmp_path, "void_clean", points[:100], normals[:100], eval_indices=np.arange(0))
    with pytest.raises(ValueError, match=r"void_clean\.pidx holds no data"):
        evaluate(tmp_path, ["void_clean"], ks=(16,), methods=("pca",), progress=False)


def test_model_patches_larger_than_the_shape_are_rejected(tmp_path, rng):
    points, normals = sphere_and_ellipsoid(rng)["sphere"]
    write_shape(tmp_path, "dot_clean", points[:11], normals[:11])
    # "auto" runs on small shapes, down to the tiny model's k1 = 12 points
    with pytest.raises(
        ValueError, match="has 11 points, fewer than the 12 neighbours of the model"
    ):
        evaluate(
            tmp_path,
            ["dot_clean"],
            model=GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING),
            classical=False,
            progress=False,
        )


def test_report_validation_messages(tmp_path):
    incomplete = shape("a_clean", "clean", {"pca@16": 1.0})
    with pytest.raises(ValueError, match=r"'a_clean' has no scores for \['pca@32'\]"):
        EvaluationReport((incomplete,), (16, 32), ("pca",), False)
    with pytest.raises(ValueError, match="has no scores for \\['model'\\]"):
        EvaluationReport((incomplete,), (16,), ("pca",), True)
    with pytest.raises(ValueError, match="appears twice"):
        EvaluationReport((incomplete, incomplete), (16,), ("pca",), False)
    with pytest.raises(ValueError, match="at least one shape"):
        EvaluationReport((), (16,), ("pca",), False)
    with pytest.raises(ValueError, match="expected a model or classical methods"):
        EvaluationReport((incomplete,), (), (), False)
    with pytest.raises(
        ValueError,
        match=re.escape(
            "EvaluationReport: expected ks and methods both empty or both given, got ks=(16,), "
            "methods=()"
        ),
    ):
        EvaluationReport((incomplete,), (16,), (), True)
    averaged = shape("a_average", AVERAGE, {"pca@16": 1.0})
    with pytest.raises(
        ValueError,
        match=re.escape(
            "EvaluationReport: expected settings other than 'average' (the column of the mean "
            "over settings), got setting 'average' for shape 'a_average'"
        ),
    ):
        EvaluationReport((incomplete, averaged), (16,), ("pca",), False)
    path = tmp_path / "other.json"
    path.write_text(json.dumps({"format": "something", "version": 1}))
    with pytest.raises(ValueError, match="expected a 'graphfit-evaluation' version 1 dict"):
        EvaluationReport.from_json(path)
