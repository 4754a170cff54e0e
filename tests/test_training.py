"""Tests of graphfit.training: configs, the patch sampler, train() with checkpoints and resume, and
dataset preparation. Data: two synthetic meshes (a sphere, a box) made here with numpy."""

import csv
import dataclasses
import itertools
import json
import math
import shutil
import signal
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch

import graphfit.training.loop as train_module
from graphfit.data.meshes import SETTINGS
from graphfit.data.pcpnet import read_shape, read_shape_list, write_shape, write_shape_list
from graphfit.losses import LossConfig
from graphfit.metrics import angle_errors_deg
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling
from graphfit.ops import KDTree
from graphfit.support import auto_patch_sampling
from graphfit.training import (
    AVERAGE_CHECKPOINT,
    BEST_CHECKPOINT,
    LAST_CHECKPOINT,
    LOG_FILE,
    STATE_FILE,
    TRAINING_SETTINGS,
    Interval,
    PatchSampler,
    TrainConfig,
    WeightAverage,
    load_train_config,
    parse_overrides,
    prepare_dataset,
    run_length,
    train,
    training_step,
    validate,
    write_split_lists,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY_TOML = CONFIGS / "tiny.toml"
POINTS_PER_SHAPE = 3000
EVAL_POINTS = 200
SPHERE_SUBDIVISIONS = 4  # 2048 faces: facet normals within ~3 degrees of the radial direction


# ---------------------------------------------------------------------------------------------
# Synthetic data
# ---------------------------------------------------------------------------------------------


def _sphere_mesh(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere: an octahedron whose faces are split in 4, ``subdivisions`` times."""
    vertices = [np.array(v, dtype=np.float64) for v in np.vstack([np.eye(3), -np.eye(3)])]
    faces = [
        (0, 1, 2), (1, 3, 2), (3, 4, 2), (4, 0, 2),
        (1, 0, 5), (3, 1, 5), (4, 3, 5), (0, 4, 5),
    ]  # fmt: skip
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}
        split = []
        for a, b, c in faces:
            ab, bc, ca = (_midpoint(vertices, cache, *edge) for edge in ((a, b), (b, c), (c, a)))
            split += [(a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca)]
        faces = split
    return np.array(vertices), np.array(faces)


def _midpoint(vertices: list, cache: dict, a: int, b: int) -> int:
    """Index of the edge midpoint of (a, b) pushed onto the unit sphere, added once."""
    key = (min(a, b), max(a, b))
    if key not in cache:
        middle = vertices[a] + vertices[b]
        vertices.append(middle / np.linalg.norm(middle))
        cache[key] = len(vertices) - 1
    return cache[key]


def _box_mesh() -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned 2 x 1.5 x 1 box, 12 outward-facing triangles."""
    corners = np.array([[x, y, z] for x in (0, 2) for y in (0, 1.5) for z in (0, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))]
    return corners, np.array(faces)


def _write_off(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(f"{x:.17g}" for x in v) for v in vertices]
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="session")
def mesh_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("meshes")
    _write_off(folder / "sphere.off", *_sphere_mesh(SPHERE_SUBDIVISIONS))
    _write_off(folder / "box.off", *_box_mesh())
    return folder


@pytest.fixture(scope="session")
def dataset(mesh_dir, tmp_path_factory) -> Path:
    """Training and validation: the sphere and the box in the six settings."""
    root = tmp_path_factory.mktemp("dataset")
    prepare_dataset(mesh_dir, root, ["box"], count=POINTS_PER_SHAPE, eval_count=EVAL_POINTS)
    return root


@pytest.fixture
def one_thread():
    """One intra-op thread (deterministic reductions), the caller's setting restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _config(dataset: Path, out_dir: Path, **overrides) -> TrainConfig:
    """configs/tiny.toml on the synthetic dataset (6 training shapes: 3 steps per epoch)."""
    base = {"data_root": str(dataset), "out_dir": str(out_dir)}
    return load_train_config(TINY_TOML, {**base, **overrides})


def _log(out_dir: Path) -> list[dict[str, str]]:
    with (out_dir / LOG_FILE).open(newline="") as file:
        return list(csv.DictReader(file))


def _losses(out_dir: Path) -> list[tuple[str, ...]]:
    """The deterministic columns of the step log (everything but the timing)."""
    return [tuple(v for k, v in row.items() if k != "seconds") for row in _log(out_dir)]


# ---------------------------------------------------------------------------------------------
# TrainConfig
# ---------------------------------------------------------------------------------------------

BASE = {"data_root": "data", "out_dir": "out"}
# The patches of configs/tiny.toml: 32 points from their 32 neighbours.
TINY_SAMPLING = PatchSampling(32, 32)


@pytest.mark.parametrize(
    ("overrides", "error", "message"),
    [
        ({"data_root": ""}, ValueError, "expected a non-empty data_root, got data_root=''"),
        ({"out_dir": 3}, TypeError, "expected out_dir to be a str, got 3"),
        ({"train_list": " "}, ValueError, "expected a non-empty train_list"),
        ({"model": "huge"}, ValueError, r"expected model.preset in \['paper', 'small', 'tiny'\]"),
        ({"model": 3}, TypeError, "expected model to be a GraphFitConfig, a preset name or a"),
        ({"model": {"preset": "tiny", "k2": 99}}, ValueError, "invalid model: .*k2 <= k1"),
        (
            {"points_per_patch": 8},
            ValueError,
            r"expected patches of at least 40 points \(k1 = 40 and the 10 coefficients of an "
            r"order-3 jet\), got points_per_patch=8",
        ),
        (
            {"points_per_patch": 64, "patch_neighbors": 32},
            ValueError,
            "expected patch_neighbors >= 64, got patch_neighbors=32",
        ),
        ({"points_per_patch": 64.0}, TypeError, "expected points_per_patch to be an int, got 64.0"),
        ({"model": {"bogus": 1}}, ValueError, r"invalid model: .*unknown keys \['bogus'\]"),
        ({"loss": {"lambda_consistency": -1.0}}, ValueError, "invalid loss: .*lambda_consistency"),
        ({"loss": 0.1}, TypeError, "expected loss to be a LossConfig or a dict, got 0.1"),
        (
            {"patch_support": "wide"},
            ValueError,
            r"expected patch_support in \('fixed', 'auto', 'wide_when_noisy'\), got 'wide'",
        ),
        ({"batch_size": 1}, ValueError, "expected batch_size >= 2, got batch_size=1"),
        ({"batch_size": 8.0}, TypeError, "expected batch_size to be an int, got 8.0"),
        ({"patches_per_shape": 0}, ValueError, "expected patches_per_shape >= 1, got .*=0"),
        ({"epochs": 0}, ValueError, "expected epochs >= 1, got epochs=0"),
        ({"validation_patches": 0}, ValueError, "expected validation_patches >= 1"),
        ({"seed": -1}, ValueError, "expected seed >= 0, got seed=-1"),
        ({"validation_seed": True}, TypeError, "expected validation_seed to be an int"),
        ({"learning_rate": 0.0}, ValueError, "expected a finite learning_rate > 0, got .*=0.0"),
        (
            {"lr_gamma": 2.0},
            ValueError,
            r"expected a finite lr_gamma in \(0, 1\], got lr_gamma=2.0",
        ),
        (
            {"lr_gamma": math.nan},
            ValueError,
            r"expected a finite lr_gamma in \(0, 1\], got lr_gamma=nan",
        ),
        ({"lr_milestones": (0.8, 0.5)}, ValueError, "expected strictly increasing lr_milestones"),
        (
            {"lr_milestones": (0.5, 1.0)},
            ValueError,
            r"expected lr_milestones as fractions of the run in \(0, 1\)",
        ),
        ({"lr_milestones": ("a",)}, TypeError, "expected lr_milestones to be a list of numbers"),
        ({"num_threads": 0}, ValueError, "expected num_threads >= 1, got num_threads=0"),
        ({"max_steps": 0}, ValueError, "expected max_steps >= 1, got max_steps=0"),
        ({"max_hours": 0}, ValueError, "expected a finite max_hours > 0, got max_hours=0"),
        ({"max_hours": "1"}, TypeError, "expected max_hours to be a number, got '1'"),
        (
            {"weight_average_decay": 1.0},
            ValueError,
            r"expected a finite weight_average_decay in \[0, 1\), got weight_average_decay=1.0",
        ),
        (
            {"weight_average_decay": -0.5},
            ValueError,
            r"expected a finite weight_average_decay in \[0, 1\), got weight_average_decay=-0.5",
        ),
        ({"weight_average_decay": "0.9"}, TypeError, "expected weight_average_decay to be a"),
        ({"device": "gpu"}, ValueError, "expected a torch device such as 'cpu' or 'cuda', got"),
        ({"device": 0}, TypeError, "expected device to be a str, got 0"),
        ({"checkpoint_every": "5 hours"}, ValueError, "expected checkpoint_every as an int of"),
        ({"checkpoint_every": 2.5}, TypeError, "expected checkpoint_every as an int of steps"),
        (
            {"checkpoint_every": "x steps"},
            ValueError,
            "expected checkpoint_every as an int .*, got checkpoint_every='x steps'",
        ),
        (  # matches the pattern's number but is none (float() refuses it)
            {"checkpoint_every": "1e steps"},
            ValueError,
            "expected checkpoint_every as an int .*, got checkpoint_every='1e steps'",
        ),
        (
            {"validate_every": "1.5 epochs"},
            ValueError,
            "expected validate_every of a whole number >= 1 of epochs, got '1.5 epochs'",
        ),
        (
            {"validate_every": 0},
            ValueError,
            "expected validate_every of a whole number >= 1 of steps, got 0",
        ),
        (
            {"validate_every": "-1 min"},
            ValueError,
            "expected validate_every of a finite > 0 minutes, got '-1 min'",
        ),
    ],
)
def test_config_validation_messages(overrides, error, message):
    with pytest.raises(error, match=f"TrainConfig: {message}"):
        TrainConfig(**{**BASE, **overrides})


def test_config_missing_and_unknown_keys():
    with pytest.raises(ValueError, match=r"missing required keys \['out_dir'\]"):
        TrainConfig.from_dict({"data_root": "d"})
    with pytest.raises(ValueError, match=r"unknown keys \['bogus'\]; valid keys are \["):
        TrainConfig.from_dict({**BASE, "bogus": 1})


def test_config_reads_the_sampling_of_an_old_model_dict():
    """A model dict as written before (P, K and use_reference_ops in it) gives the run its
    sampling; K = P is kept as None; a K without its P, or a disagreeing top level, is refused."""
    small = GraphFitConfig.small().to_dict()
    old = {**small, "points_per_patch": 128, "patch_neighbors": 160, "use_reference_ops": False}
    config = TrainConfig.from_dict({**BASE, "model": old})
    assert config.model == GraphFitConfig.small() and config.sampling == (128, 160)
    assert config == TrainConfig(**BASE, model="small", points_per_patch=128, patch_neighbors=160)
    same = {**old, "patch_neighbors": None}
    assert TrainConfig.from_dict({**BASE, "model": same}).patch_neighbors is None
    assert TrainConfig(**BASE, points_per_patch=64, patch_neighbors=64).patch_neighbors is None
    agreeing = {**BASE, "model": old, "points_per_patch": 128, "patch_neighbors": 160}
    assert TrainConfig.from_dict(agreeing) == config
    with pytest.raises(
        ValueError,
        match=r"TrainConfig: expected the model's old patch sampling \(128, 160\) to agree with "
        r"points_per_patch and patch_neighbors, got \(128, 256\)",
    ):
        TrainConfig.from_dict({**agreeing, "patch_neighbors": 256})
    with pytest.raises(
        ValueError,
        match=r"TrainConfig: model: expected the patch sampling apart from the model's "
        r"architecture, got patch_neighbors=160 in the model config",
    ):
        TrainConfig.from_dict({**BASE, "model": {"preset": "small", "patch_neighbors": 160}})


def test_config_defaults_are_the_paper_schedule():
    config = TrainConfig(**BASE)
    assert config.model == GraphFitConfig.paper()
    assert config.loss == LossConfig()
    assert (config.batch_size, config.patches_per_shape, config.epochs) == (256, 1000, 600)
    assert (config.learning_rate, config.lr_gamma) == (1e-3, 0.1)
    assert run_length(config, 32) == (125, 75_000, (25_000, 62_500))  # epochs 200 and 500


@pytest.mark.parametrize(
    ("value", "interval", "text"),
    [
        (300, Interval(300, "steps"), "300 steps"),
        ("2 epoch", Interval(2, "epochs"), "2 epochs"),
        (" 1.5 min ", Interval(1.5, "minutes"), "1.5 minutes"),
        ("10 Minutes", Interval(10.0, "minutes"), "10 minutes"),
        ("0.123456789 min", Interval(0.123456789, "minutes"), "0.123456789 minutes"),
        (12_345_678, Interval(12_345_678, "steps"), "12345678 steps"),
    ],
)
def test_intervals(value, interval, text):
    config = TrainConfig(**BASE, checkpoint_every=value)
    assert config.checkpoint_interval == interval
    assert config.checkpoint_every == text


def test_config_round_trip_and_model_forms():
    config = TrainConfig(**BASE, model={"preset": "tiny", "jet_order": 2}, lr_milestones=[0.5])
    assert config.model == dataclasses.replace(GraphFitConfig.tiny(), jet_order=2)
    assert config.lr_milestones == (0.5,)
    data = config.to_dict()
    assert isinstance(data["model"], dict) and isinstance(data["loss"], dict)
    json.dumps(data)  # plain data
    assert TrainConfig.from_dict(data) == config
    assert TrainConfig(**BASE, model="small").model == GraphFitConfig.small()
    assert TrainConfig(**{**BASE, "data_root": Path("x")}).data_root == "x"


# ---------------------------------------------------------------------------------------------
# TOML files and overrides
# ---------------------------------------------------------------------------------------------


def test_shipped_configs_load():
    tiny = load_train_config(TINY_TOML)
    assert tiny.model == GraphFitConfig.tiny() and tiny.num_threads == 1
    small = load_train_config(CONFIGS / "small.toml")
    assert small.model == GraphFitConfig.small()
    assert (small.batch_size, small.max_hours, small.device) == (64, 1.5, "cpu")
    assert small.validation_patches == 1000
    assert small.checkpoint_interval == Interval(5.0, "minutes")
    # 39 training meshes x the six settings
    assert run_length(small, 39 * len(TRAINING_SETTINGS)) == (234, 3744, (1248, 3120))
    # The campaign: cosine cycles of 21, 42, 84, 168 and 336 epochs end exactly with the run,
    # at 9.75M patches (10M with the shipped model's 0.5M before)
    campaign = load_train_config(CONFIGS / "campaign.toml")
    assert (campaign.lr_schedule, campaign.precision, campaign.compile) == (
        "cosine",
        "float32",
        True,
    )
    assert campaign.epochs == sum(campaign.lr_cycle_epochs * 2**cycle for cycle in range(5))
    length = run_length(campaign, 39 * len(TRAINING_SETTINGS))
    assert 9.7e6 < length.total_steps * campaign.batch_size < 9.8e6
    assert campaign.weight_average_decay == 0.999
    # Its experiment differs only in the patches (and where it writes; it ran in bfloat16, before
    # the campaign moved to float32 and took a weight average)
    second = load_train_config(CONFIGS / "campaign_auto.toml")
    assert (campaign.patch_support, second.patch_support) == ("fixed", "auto")
    assert (second.precision, campaign.precision) == ("auto", "float32")
    fixed = dataclasses.replace(second, patch_support="fixed", out_dir=campaign.out_dir)
    averaged = dataclasses.replace(fixed, weight_average_decay=campaign.weight_average_decay)
    assert dataclasses.replace(averaged, precision=campaign.precision) == campaign
    # The equal-compute experiment on the noisy shapes' patches, and its control
    finetune = load_train_config(CONFIGS / "finetune_wide_when_noisy.toml")
    control = load_train_config(
        CONFIGS / "finetune_wide_when_noisy.toml",
        parse_overrides(["patch_support=fixed", "out_dir=runs/finetune_fixed"]),
    )
    assert (finetune.patch_support, control.patch_support) == ("wide_when_noisy", "fixed")
    assert finetune.sampling == control.sampling == campaign.sampling
    assert (
        dataclasses.replace(control, patch_support="wide_when_noisy", out_dir=finetune.out_dir)
        == finetune
    )
    assert run_length(finetune, 39 * len(TRAINING_SETTINGS)).total_steps == 1170
    # One warm restart from the shipped weights, sized to a session by --set epochs=N
    session = load_train_config(CONFIGS / "session_cycle.toml", parse_overrides(["epochs=24"]))
    assert session.init_checkpoint == campaign.init_checkpoint
    assert (session.sampling, session.precision) == (campaign.sampling, campaign.precision)
    assert (session.lr_schedule, session.lr_cycle_epochs) == ("cosine", None)
    assert run_length(session, 39 * len(TRAINING_SETTINGS)).total_steps == 5616
    paper = load_train_config(CONFIGS / "paper.toml")
    assert paper.model == GraphFitConfig.paper() and paper.device == "cuda"
    assert run_length(paper, 32) == (125, 75_000, (25_000, 62_500))


def test_overrides():
    parsed = parse_overrides(
        [
            "batch_size=32",
            "model.jet_order = 2",
            "device=cuda",
            "checkpoint_every=5 minutes",
            "lr_milestones=[0.5, 0.9]",
            "max_hours=0.25",
            "out_dir=runs/x",
        ]
    )
    assert parsed == {
        "batch_size": 32,
        "model.jet_order": 2,
        "device": "cuda",
        "checkpoint_every": "5 minutes",
        "lr_milestones": [0.5, 0.9],
        "max_hours": 0.25,
        "out_dir": "runs/x",
    }
    parsed["device"] = "cpu"
    config = load_train_config(TINY_TOML, parsed)
    assert config.model == dataclasses.replace(GraphFitConfig.tiny(), jet_order=2)
    assert (config.batch_size, config.max_hours, config.out_dir) == (32, 0.25, "runs/x")
    assert config.lr_milestones == (0.5, 0.9)
    small = load_train_config(TINY_TOML, {"model.preset": "small", "loss.lambda_log_weight": 0})
    assert small.model == GraphFitConfig.small() and small.loss.lambda_log_weight == 0
    with pytest.raises(ValueError, match="expected an override 'key=value', got 'batch_size'"):
        parse_overrides(["batch_size"])


def test_toml_errors(tmp_path):
    with pytest.raises(ValueError, match=r"tiny.toml: unknown override key 'bogus'; valid keys"):
        load_train_config(TINY_TOML, {"bogus": 1})
    with pytest.raises(ValueError, match=r"unknown override key 'batch_size.x'"):
        load_train_config(TINY_TOML, {"batch_size.x": 1})
    with pytest.raises(ValueError, match=r"invalid model: .*unknown keys \['k9'\]"):
        load_train_config(TINY_TOML, {"model.k9": 1})
    with pytest.raises(ValueError, match="tiny.toml: TrainConfig: expected batch_size >= 2"):
        load_train_config(TINY_TOML, {"batch_size": 1})
    bad = tmp_path / "bad.toml"
    bad.write_text("bogus = 1\n" + TINY_TOML.read_text())
    with pytest.raises(ValueError, match=r"bad.toml: TrainConfig.from_dict: unknown keys \['bog"):
        load_train_config(bad)
    bad.write_text("batch_size = \n")
    with pytest.raises(ValueError, match="bad.toml: invalid TOML"):
        load_train_config(bad)
    bad.write_text('out_dir = "o"\n')
    with pytest.raises(ValueError, match=r"bad.toml: .*missing required keys \['data_root'\]"):
        load_train_config(bad)
    with pytest.raises(FileNotFoundError, match="config file not found"):
        load_train_config(tmp_path / "missing.toml")


# ---------------------------------------------------------------------------------------------
# The patch sampler
# ---------------------------------------------------------------------------------------------


def test_sampler_ground_truth_is_in_the_patch_frame(dataset, generator):
    sampler = PatchSampler(dataset, ["sphere_clean"], TINY_SAMPLING, generator)
    batch = sampler.sample(64)
    shape = read_shape(dataset, "sphere_clean")
    assert batch.points.shape == (64, 32, 3)
    assert batch.gt_neighbor_normals.shape == (64, 32, 3)
    world = torch.from_numpy(shape.normals)[batch.point_index]  # (B, 3)
    expected = (batch.rotation.transpose(1, 2) @ world[:, :, None])[:, :, 0]  # R^T n
    torch.testing.assert_close(batch.gt_normal, expected, rtol=0, atol=1e-6)
    # the facet normals are close to the sphere's radial normals
    radial = torch.from_numpy(shape.points)[batch.point_index]
    radial_local = (batch.rotation.transpose(1, 2) @ radial[:, :, None])[:, :, 0]
    assert angle_errors_deg(batch.gt_normal, radial_local).max() < 5
    # the PCA z axis of the patch is close to the normal
    assert batch.gt_normal[:, 2].abs().min() > 0.9
    # neighbour normals: the same rotation applied to the normals of the patch points
    idx = sampler._trees[0].extract_patches(batch.point_index, 32).idx
    neighbours = torch.from_numpy(shape.normals)[idx]  # (B, P, 3)
    torch.testing.assert_close(
        batch.gt_neighbor_normals, neighbours @ batch.rotation, rtol=0, atol=1e-6
    )
    # the query point is the first patch point, at the origin
    assert batch.points[:, 0].abs().max() == 0


def test_sampler_refuses_an_empty_selection(dataset, generator):
    sampler = PatchSampler(dataset, ["sphere_clean"], TINY_SAMPLING, generator)
    none = torch.zeros(0, dtype=torch.int64)
    with pytest.raises(
        ValueError, match=r"PatchSampler: expected at least one \(shape, point\) pair, got none"
    ):
        sampler.patches(none, none)


def test_sampler_is_driven_by_its_generator(dataset):
    names = read_shape_list(dataset / "train.txt")
    first = PatchSampler(dataset, names, TINY_SAMPLING, torch.Generator().manual_seed(3))
    second = PatchSampler(dataset, names, TINY_SAMPLING, torch.Generator().manual_seed(3))
    torch.manual_seed(123)  # the global RNG plays no part
    a = first.sample(16)
    torch.manual_seed(456)
    b = second.sample(16)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)
    assert not torch.equal(first.sample(16).point_index, a.point_index)


def test_sampler_draws_equally_from_shapes(dataset, generator):
    names = read_shape_list(dataset / "train.txt")
    sampler = PatchSampler(dataset, names, TINY_SAMPLING, generator)
    counts = torch.bincount(sampler.sample(6000).shape_index, minlength=len(names))
    assert len(sampler) == len(names) == len(TRAINING_SETTINGS)
    assert counts.min() > 900 and counts.max() < 1100  # 1000 expected, sd ~27


def test_fixed_patches_spread_over_shapes_on_eval_points(dataset, generator):
    names = read_shape_list(dataset / "validation.txt")
    sampler = PatchSampler(dataset, names, TINY_SAMPLING, generator)
    (batch,) = sampler.fixed_patches(50)  # one patch size, one batch
    counts = torch.bincount(batch.shape_index, minlength=len(names)).tolist()
    assert counts == [9, 9, 8, 8, 8, 8]
    for index, name in enumerate(names):
        chosen = batch.point_index[batch.shape_index == index]
        assert len(set(chosen.tolist())) == len(chosen)  # no repeats
        assert set(chosen.tolist()) <= set(read_shape(dataset, name).eval_indices.tolist())


def test_sampler_errors(dataset, tmp_path, generator):
    config = TINY_SAMPLING
    with pytest.raises(
        TypeError,
        match=r"PatchSampler: expected sampling as a PatchSampling\(P, K\) or a function of a "
        "KDTree returning one, got GraphFitConfig",
    ):
        PatchSampler(dataset, ["sphere_clean"], GraphFitConfig.tiny(), generator)
    with pytest.raises(
        TypeError,
        match=r"expected the sampling function to return a PatchSampling\(P, K\), got int for "
        "shape 'sphere_clean'",
    ):
        PatchSampler(dataset, ["sphere_clean"], lambda tree: 32, generator)
    with pytest.raises(TypeError, match="PatchSampler: expected a CPU torch.Generator, got 0"):
        PatchSampler(dataset, ["sphere_clean"], config, 0)
    with pytest.raises(ValueError, match="PatchSampler: expected at least one shape name"):
        PatchSampler(dataset, [], config, generator)
    points = np.random.default_rng(0).normal(size=(40, 3))
    write_shape(tmp_path, "bare", points, None)
    with pytest.raises(ValueError, match="shape 'bare' in .* has no normals"):
        PatchSampler(tmp_path, ["bare"], config, generator)
    write_shape(tmp_path, "few", points[:20], points[:20])
    with pytest.raises(ValueError, match="at least patch_neighbors = 32 points, got 20"):
        PatchSampler(tmp_path, ["few"], config, generator)
    with pytest.raises(ValueError, match="at least patch_neighbors = 5000 points, got 3000"):
        PatchSampler(dataset, ["sphere_clean"], lambda tree: PatchSampling(32, 5000), generator)
    mixed = PatchSampler(dataset, ["sphere_clean", "sphere_noise_high"], _alternating(), generator)
    with pytest.raises(
        ValueError, match=r"expected shapes of one patch size in a batch, got sizes \[16, 32\]"
    ):
        mixed.patches(torch.tensor([0, 1]), torch.tensor([0, 0]))


def _alternating():
    """A sampling function giving the shapes, in the order read, 16 points from 16 neighbours
    and 32 from 64 by turns."""
    choices = itertools.cycle([PatchSampling(16, 16), PatchSampling(32, 64)])
    return lambda tree: next(choices)


def test_sampler_batches_hold_one_patch_size_and_shapes_stay_uniform(dataset, generator):
    names = read_shape_list(dataset / "train.txt")
    sampler = PatchSampler(dataset, names, _alternating(), generator)
    assert sampler.samplings == [PatchSampling(16, 16), PatchSampling(32, 64)] * 3
    counts = torch.zeros(len(names), dtype=torch.int64)
    sizes_seen = set()
    for _ in range(300):
        batch = sampler.sample(20)
        sizes = {sampler.samplings[s].points_per_patch for s in batch.shape_index.tolist()}
        assert sizes == {batch.points.shape[1]}
        sizes_seen |= sizes
        counts += torch.bincount(batch.shape_index, minlength=len(names))
    assert sizes_seen == {16, 32}
    # 1000 expected per shape; a batch's shapes share a size, so the sd is ~63, not ~30.
    assert counts.min() > 750 and counts.max() < 1250, counts


def test_fixed_patches_give_one_batch_per_patch_size(dataset, generator):
    names = read_shape_list(dataset / "validation.txt")
    sampler = PatchSampler(dataset, names, _alternating(), generator)
    batches = sampler.fixed_patches(50)
    assert [batch.points.shape[1] for batch in batches] == [16, 32]
    shapes = torch.cat([batch.shape_index for batch in batches])
    assert torch.bincount(shapes, minlength=len(names)).tolist() == [9, 9, 8, 8, 8, 8]
    for batch, size in zip(batches, (16, 32), strict=True):
        assert {sampler.samplings[s].points_per_patch for s in batch.shape_index.tolist()} == {size}


# ---------------------------------------------------------------------------------------------
# Steps and validation
# ---------------------------------------------------------------------------------------------


def test_loss_decreases_on_a_fixed_batch(dataset, generator, one_thread):
    names = read_shape_list(dataset / "train.txt")
    batch = PatchSampler(dataset, names, TINY_SAMPLING, generator).sample(16)
    model = GraphFit(GraphFitConfig.tiny())
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = [training_step(model, optimizer, batch, LossConfig())["loss"] for _ in range(50)]
    assert losses[-1] < 0.65 * losses[0], losses  # falls by about half in 50 steps


def test_training_step_rejects_a_non_finite_loss(dataset, generator):
    batch = PatchSampler(dataset, ["sphere_clean"], TINY_SAMPLING, generator).sample(4)
    model = GraphFit(GraphFitConfig.tiny())
    before = {k: v.clone() for k, v in model.state_dict().items()}
    bad = batch._replace(gt_normal=torch.full_like(batch.gt_normal, math.nan))
    optimizer = torch.optim.Adam(model.parameters())
    with pytest.raises(FloatingPointError, match="training_step: the loss is not finite"):
        training_step(model, optimizer, bad, LossConfig())
    for name, value in model.state_dict().items():
        if not name.endswith(("running_mean", "running_var", "num_batches_tracked")):
            assert torch.equal(value, before[name]), name


class _ConstantNormal(torch.nn.Module):
    """Predicts the z axis for every patch."""

    class Output(NamedTuple):
        normal: torch.Tensor

    def forward(self, points):
        return self.Output(torch.tensor([0.0, 0.0, 1.0]).expand(len(points), 3))


def test_validate_is_the_mean_of_per_shape_rmse(dataset, generator):
    names = read_shape_list(dataset / "validation.txt")
    (batch,) = PatchSampler(dataset, names, TINY_SAMPLING, generator).fixed_patches(40)
    model = _ConstantNormal().train()
    result = validate(model, [batch], batch_size=7)
    assert model.training  # mode restored
    z = torch.tensor([0.0, 0.0, 1.0]).expand(40, 3)
    errors = angle_errors_deg(z, batch.gt_normal)
    per_shape = [errors[batch.shape_index == s].square().mean().sqrt() for s in range(6)]
    assert result["rmse_deg"] == pytest.approx(torch.stack(per_shape).mean().item(), rel=1e-12)
    assert result["pgp5"] == pytest.approx((errors < 5).double().mean().item())
    assert result["pgp10"] == pytest.approx((errors < 10).double().mean().item())


# ---------------------------------------------------------------------------------------------
# train()
# ---------------------------------------------------------------------------------------------


def _validation_rmse(checkpoint: Path, config: TrainConfig, sampling) -> float:
    """The validation RMSE of a checkpoint's weights, recomputed as a run validates: on the
    fixed patches of its validation shapes (``validation_seed``), the model's inference copy."""
    root = Path(config.data_root)
    names = read_shape_list(root / config.validation_list)
    generator = torch.Generator().manual_seed(config.validation_seed)
    batches = PatchSampler(root, names, sampling, generator).fixed_patches(
        config.validation_patches
    )
    model = GraphFit.from_checkpoint(checkpoint)
    return validate(model, batches, config.batch_size)["rmse_deg"]


def test_train_writes_checkpoints_that_load(dataset, tmp_path):
    config = _config(dataset, tmp_path / "run")
    path = train(config, progress=False)
    assert path == tmp_path / "run" / LAST_CHECKPOINT
    written = sorted(p.name for p in (tmp_path / "run").iterdir())
    assert written == [BEST_CHECKPOINT, "config.json", LAST_CHECKPOINT, STATE_FILE, LOG_FILE]
    last = torch.load(path, weights_only=True)
    meta = last["metadata"]
    assert TrainConfig.from_dict(meta["train_config"]) == config
    assert (meta["step"], meta["epoch"], meta["total_steps"]) == (6, 2, 6)
    assert meta["patches_seen"] == 6 * config.batch_size
    assert meta["device"] == "cpu" and meta["torch_version"] == str(torch.__version__)
    assert meta["graphfit_version"] and math.isfinite(meta["elapsed_hours"])
    assert meta["git_hash"] is None or len(meta["git_hash"]) >= 40
    history = meta["validation_history"]
    assert [entry["step"] for entry in history] == [3, 6]  # every epoch of 3 steps
    assert meta["best_validation_rmse_deg"] == min(entry["rmse_deg"] for entry in history)
    best = torch.load(tmp_path / "run" / BEST_CHECKPOINT, weights_only=True)
    assert best["metadata"]["step"] == meta["best_step"]
    # The record is the weights' own: recomputed from best.pt on the run's validation patches.
    recomputed = _validation_rmse(tmp_path / "run" / BEST_CHECKPOINT, config, config.sampling)
    assert recomputed == pytest.approx(meta["best_validation_rmse_deg"], rel=1e-6)

    state = torch.load(tmp_path / "run" / STATE_FILE, weights_only=True)
    for loaded in (GraphFit.from_checkpoint(path), GraphFit.from_checkpoint(best)):
        assert loaded.config == config.model and not loaded.training
    model = GraphFit.from_checkpoint(path)
    for name, value in model.state_dict().items():
        assert torch.equal(value, state["model"][name])
    assert len(_log(tmp_path / "run")) == 6


def test_train_with_automatic_patch_support(dataset, tmp_path, monkeypatch):
    """patch_support="auto": each shape trains and validates on the patches that
    inference chooses for it: 24 points from 24 neighbours where a shape reads clean, 32 from 32
    elsewhere (none of these shapes is noisy enough for 32 from 96)."""
    sizes = []

    def recording_step(model, optimizer, batch, *args):
        sizes.append(batch.points.shape[1])
        return training_step(model, optimizer, batch, *args)

    monkeypatch.setattr(train_module, "training_step", recording_step)
    config = _config(dataset, tmp_path / "run", patch_support="auto", epochs=4)
    train(config, progress=False)
    names = read_shape_list(dataset / "train.txt")
    chosen = [
        auto_patch_sampling(
            KDTree(torch.from_numpy(read_shape(dataset, n).points)), config.model, 32
        )
        for n in names
    ]
    assert {s.points_per_patch for s in chosen} == {24, 32}
    assert set(sizes) == {24, 32} and len(sizes) == 12
    meta = torch.load(tmp_path / "run" / LAST_CHECKPOINT, weights_only=True)["metadata"]
    assert meta["train_config"]["patch_support"] == "auto"
    # Validated on the automatic patches too: recomputed from best.pt with them.
    recomputed = _validation_rmse(
        tmp_path / "run" / BEST_CHECKPOINT,
        config,
        lambda tree: auto_patch_sampling(tree, config.model, config.points_per_patch),
    )
    assert recomputed == pytest.approx(meta["best_validation_rmse_deg"], rel=1e-6)


# Noise (in units of the sphere's radius) that lifts a sphere's noise level above NOISY_LEVEL,
# where inference widens the support (the dataset's noise_high reads 0.17).
NOISIER_THAN_NOISY = 0.1


def test_train_with_wide_support_when_noisy(dataset, tmp_path, monkeypatch):
    """patch_support="wide_when_noisy": the noisy shapes train and validate on inference's wide
    patches (32 points from 96 neighbours), every other shape on the config's 32 from 32."""
    root = tmp_path / "data"
    shutil.copytree(dataset, root)
    sphere = read_shape(root, "sphere_clean")
    noise = np.random.default_rng(0).normal(0.0, NOISIER_THAN_NOISY, sphere.points.shape)
    write_shape(root, "sphere_noisier", sphere.points + noise, sphere.normals)
    for listing in ("train.txt", "validation.txt"):
        write_shape_list(root / listing, [*read_shape_list(root / listing), "sphere_noisier"])
    samplings = {}

    class RecordingSampler(train_module.PatchSampler):
        def __init__(self, root, names, sampling, generator):
            super().__init__(root, names, sampling, generator)
            samplings.update(zip(self.names, self.samplings, strict=True))

    monkeypatch.setattr(train_module, "PatchSampler", RecordingSampler)
    config = _config(root, tmp_path / "run", patch_support="wide_when_noisy", epochs=2)

    def expected(tree: KDTree) -> PatchSampling:
        inference = auto_patch_sampling(tree, config.model, config.points_per_patch)
        return inference if inference.patch_neighbors > config.points_per_patch else TINY_SAMPLING

    train(config, progress=False)
    for name, chosen in samplings.items():
        assert chosen == expected(KDTree(torch.from_numpy(read_shape(root, name).points))), name
    assert samplings["sphere_noisier"] == PatchSampling(32, 96)
    assert set(samplings.values()) == {PatchSampling(32, 96), TINY_SAMPLING}
    meta = torch.load(tmp_path / "run" / LAST_CHECKPOINT, weights_only=True)["metadata"]
    assert meta["train_config"]["patch_support"] == "wide_when_noisy"
    recomputed = _validation_rmse(tmp_path / "run" / BEST_CHECKPOINT, config, expected)
    assert recomputed == pytest.approx(meta["best_validation_rmse_deg"], rel=1e-6)


def test_the_final_validation_reaches_the_checkpoints(dataset, tmp_path):
    """A run whose last step was checkpointed in the loop and not validated there validates it
    at the end, and writes the checkpoints again with that validation."""
    config = _config(dataset, tmp_path / "run", checkpoint_every=1, validate_every=100, max_steps=4)
    train(config, progress=False)
    last = torch.load(tmp_path / "run" / LAST_CHECKPOINT, weights_only=True)["metadata"]
    state = torch.load(tmp_path / "run" / STATE_FILE, weights_only=True)
    assert [entry["step"] for entry in last["validation_history"]] == [4]
    assert [entry["step"] for entry in state["validation_history"]] == [4]


def test_train_is_deterministic(dataset, tmp_path):
    train(_config(dataset, tmp_path / "a"), progress=False)
    train(_config(dataset, tmp_path / "b"), progress=False)
    train(_config(dataset, tmp_path / "c", seed=1), progress=False)
    assert _losses(tmp_path / "a") == _losses(tmp_path / "b")
    assert _losses(tmp_path / "a") != _losses(tmp_path / "c")


def test_resume_repeats_the_uninterrupted_run(dataset, tmp_path):
    # 6 steps per epoch, 12 steps; the lr drops at steps 6 and 9, after the interruption.
    settings = {"patches_per_shape": 8}
    full = train(_config(dataset, tmp_path / "full", **settings), progress=False)
    part = _config(dataset, tmp_path / "part", max_steps=3, **settings)
    train(part, progress=False)
    assert torch.load(tmp_path / "part" / STATE_FILE, weights_only=True)["step"] == 3
    rest = _config(dataset, tmp_path / "part", **settings)  # max_steps may change on resume
    resumed = train(rest, resume=tmp_path / "part" / STATE_FILE, progress=False)

    assert _losses(tmp_path / "part") == _losses(tmp_path / "full")
    lrs = [float(row["lr"]) for row in _log(tmp_path / "full")]
    assert lrs == pytest.approx([1e-3] * 6 + [1e-4] * 3 + [1e-5] * 3)
    a, b = torch.load(full, weights_only=True), torch.load(resumed, weights_only=True)
    for name, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][name]), name
    for key in ("step", "epoch", "patches_seen"):
        assert a["metadata"][key] == b["metadata"][key]
    # the resumed run validated once more (when it stopped at step 3)
    assert [e["step"] for e in b["metadata"]["validation_history"]] == [3, 6, 12]
    last_a, last_b = (
        a["metadata"]["validation_history"][-1],
        b["metadata"]["validation_history"][-1],
    )
    for key in ("step", "rmse_deg", "pgp5", "pgp10"):
        assert last_a[key] == last_b[key], key
    sa = torch.load(tmp_path / "full" / STATE_FILE, weights_only=True)
    sb = torch.load(tmp_path / "part" / STATE_FILE, weights_only=True)
    assert torch.equal(sa["generator"], sb["generator"])
    assert sa["scheduler"]["last_epoch"] == sb["scheduler"]["last_epoch"] == 12


def test_resume_of_a_state_written_before_the_sampling_left_the_model(dataset, tmp_path):
    """A last_state.pt as graphfit wrote it before (the patch sampling and use_reference_ops in
    the model's dict, as runs/campaign's): it resumes under today's config of the run (the
    sampling at the top level) and repeats the uninterrupted run."""
    full = train(_config(dataset, tmp_path / "full"), progress=False)
    train(_config(dataset, tmp_path / "part", max_steps=3), progress=False)
    path = tmp_path / "part" / STATE_FILE
    state = torch.load(path, weights_only=True)
    old = dict(state["train_config"])
    points, neighbors = old.pop("points_per_patch"), old.pop("patch_neighbors")
    old["model"] = {
        "points_per_patch": points, "patch_neighbors": neighbors, **old["model"],
        "use_reference_ops": False,
    }  # fmt: skip
    torch.save({**state, "train_config": old}, path)
    assert TrainConfig.from_dict(old) == _config(dataset, tmp_path / "part", max_steps=3)
    resumed = train(_config(dataset, tmp_path / "part"), resume=path, progress=False)
    assert _losses(tmp_path / "part") == _losses(tmp_path / "full")
    a, b = torch.load(full, weights_only=True), torch.load(resumed, weights_only=True)
    for name, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][name]), name
    assert b["metadata"]["patch_sampling"] == {"points": 32, "neighbors": 32}


def test_resume_from_a_carried_checkpoint_continues_the_schedule(
    dataset, tmp_path, tiny_checkpoint
):
    """A run's last.pt, copied alone to another folder (as a session commits it for the next
    machine, where the run's init_checkpoint may be missing): resumed at its end it changes
    nothing; continued, the schedule goes on at its step (the lr of the uninterrupted run at
    every step), with the counters and validation history carried, on a new stream of
    patches."""
    initial = tmp_path / "initial.pt"
    shutil.copy(tiny_checkpoint, initial)
    # 12 steps; the lr drops at steps 6 and 9
    settings = {"patches_per_shape": 8, "init_checkpoint": str(initial)}
    full = tmp_path / "full"
    train(_config(dataset, full, **settings), progress=False)
    train(_config(dataset, tmp_path / "part", max_steps=7, **settings), progress=False)
    carried = tmp_path / "carried.pt"
    shutil.copy(tmp_path / "part" / LAST_CHECKPOINT, carried)
    initial.unlink()  # not on the next machine
    elsewhere = tmp_path / "elsewhere"
    same = train(
        _config(dataset, elsewhere, max_steps=7, **settings), resume=carried, progress=False
    )
    before, after = torch.load(carried, weights_only=True), torch.load(same, weights_only=True)
    for name, value in before["state_dict"].items():
        assert torch.equal(value, after["state_dict"][name]), name
    assert after["metadata"]["validation_history"] == before["metadata"]["validation_history"]
    shutil.rmtree(elsewhere)
    resumed = train(_config(dataset, elsewhere, **settings), resume=carried, progress=False)
    rows = _log(elsewhere)
    assert [int(row["step"]) for row in rows] == list(range(8, 13))
    full_rates = {int(row["step"]): float(row["lr"]) for row in _log(full)}
    assert [float(row["lr"]) for row in rows] == pytest.approx(
        [full_rates[s] for s in range(8, 13)]
    )
    meta = torch.load(resumed, weights_only=True)["metadata"]
    full_meta = torch.load(full / LAST_CHECKPOINT, weights_only=True)["metadata"]
    assert meta["step"] == 12 and meta["patches_seen"] == full_meta["patches_seen"]
    carried_steps = [entry["step"] for entry in before["metadata"]["validation_history"]]
    assert [entry["step"] for entry in meta["validation_history"]] == [*carried_steps, 12]
    # another stream of patches than the uninterrupted run's from step 8 on
    assert [row["normal"] for row in rows] != [row["normal"] for row in _log(full)[7:]]


def test_resume_refuses_a_checkpoint_no_run_wrote(dataset, tmp_path, tiny_checkpoint):
    with pytest.raises(
        ValueError,
        match=r"train: cannot resume from .*: its metadata has no 'train_config', so no run "
        "wrote it; pass it as init_checkpoint",
    ):
        train(_config(dataset, tmp_path / "run"), resume=tiny_checkpoint, progress=False)


def test_weight_average_is_a_mean_then_an_exponential_average():
    """With decay 0.75 (a horizon of 4 steps) the average of w_1 .. w_5 is their plain mean up
    to w_4, then 0.75 a + 0.25 w_5, for the parameters and the BatchNorm statistics; the integer
    batch counts are the model's; the model it averages is left alone."""
    decay = 0.75
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING)
    floating = {n: t for n, t in model.state_dict().items() if t.is_floating_point()}
    counts = {n: t for n, t in model.state_dict().items() if not t.is_floating_point()}
    assert any("running_mean" in name for name in floating)
    assert counts and all("num_batches_tracked" in name for name in counts)
    average = WeightAverage(model, decay)
    assert (average.updates, average.decay) == (0, decay) and average.model is not model
    generator = torch.Generator().manual_seed(0)
    snapshots = []
    for update in range(1, 6):
        with torch.no_grad():
            for tensor in floating.values():
                tensor.copy_(torch.randn(tensor.shape, generator=generator))
            for tensor in counts.values():
                tensor.fill_(10 * update)
        snapshots.append({n: t.clone() for n, t in floating.items()})
        average.update(model)
        if update == 3:
            for name, tensor in average.model.state_dict().items():
                if name in floating:
                    mean = sum(snapshot[name] for snapshot in snapshots) / 3
                    torch.testing.assert_close(tensor, mean, rtol=1e-5, atol=1e-6)
    assert average.updates == 5
    averaged = average.model.state_dict()
    assert average.model.patch_sampling == TINY_SAMPLING
    for name, tensor in floating.items():
        mean_of_four = sum(snapshot[name] for snapshot in snapshots[:4]) / 4
        expected = decay * mean_of_four + (1 - decay) * snapshots[4][name]
        torch.testing.assert_close(averaged[name], expected, rtol=1e-5, atol=1e-6)
        assert torch.equal(tensor, snapshots[4][name]), name  # the model keeps its own weights
    for name in counts:
        assert averaged[name].item() == 50, name

    restored = WeightAverage(model, decay)
    restored.load_state_dict(average.state_dict())
    assert restored.updates == 5
    for name, tensor in restored.model.state_dict().items():
        assert torch.equal(tensor, averaged[name]), name


@pytest.mark.parametrize(
    ("decay", "error", "message"),
    [
        (1.0, ValueError, r"expected a finite decay in \[0, 1\), got decay=1.0"),
        (math.nan, ValueError, r"expected a finite decay in \[0, 1\), got decay=nan"),
        (True, TypeError, "expected decay to be a number, got True"),
    ],
)
def test_weight_average_rejects_a_decay_outside_0_1(decay, error, message):
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=TINY_SAMPLING)
    with pytest.raises(error, match=f"WeightAverage: {message}"):
        WeightAverage(model, decay)


def test_train_writes_and_validates_the_weight_average(dataset, tmp_path):
    """average.pt holds the running average, validated next to the weights: with decay 0 it is
    the last step's weights exactly; with 0.5 it differs from them, and the validation history's
    average_rmse_deg is its own (recomputed from average.pt)."""
    copy = _config(dataset, tmp_path / "copy", weight_average_decay=0.0)
    train(copy, progress=False)
    last = torch.load(tmp_path / "copy" / LAST_CHECKPOINT, weights_only=True)
    average = torch.load(tmp_path / "copy" / AVERAGE_CHECKPOINT, weights_only=True)
    for name, value in last["state_dict"].items():
        if value.is_floating_point():
            assert torch.equal(value, average["state_dict"][name]), name
    history = last["metadata"]["validation_history"]
    assert all(entry["average_rmse_deg"] == entry["rmse_deg"] for entry in history)

    config = _config(dataset, tmp_path / "half", weight_average_decay=0.5)
    train(config, progress=False)
    written = sorted(p.name for p in (tmp_path / "half").iterdir())
    assert written == sorted(
        [AVERAGE_CHECKPOINT, BEST_CHECKPOINT, "config.json", LAST_CHECKPOINT, STATE_FILE, LOG_FILE]
    )
    last = torch.load(tmp_path / "half" / LAST_CHECKPOINT, weights_only=True)
    average = torch.load(tmp_path / "half" / AVERAGE_CHECKPOINT, weights_only=True)
    meta = average["metadata"]
    assert meta["weight_average"] == {"decay": 0.5, "updates": 6}
    assert meta["step"] == last["metadata"]["step"] == 6
    assert not torch.equal(
        last["state_dict"]["head.0.0.weight"], average["state_dict"]["head.0.0.weight"]
    )
    entry = meta["validation_history"][-1]
    assert {"average_rmse_deg", "average_pgp5", "average_pgp10"} <= set(entry)
    recomputed = _validation_rmse(tmp_path / "half" / AVERAGE_CHECKPOINT, config, config.sampling)
    assert recomputed == pytest.approx(entry["average_rmse_deg"], rel=1e-6)
    assert entry["average_rmse_deg"] != entry["rmse_deg"]
    loaded = GraphFit.from_checkpoint(tmp_path / "half" / AVERAGE_CHECKPOINT)
    assert loaded.config == config.model and loaded.patch_sampling == config.sampling


def test_resume_carries_the_weight_average(dataset, tmp_path):
    """Resumed from last_state.pt the average goes on exactly as in the uninterrupted run; a
    run resumed with averaging turned on (a state without an average) starts a new one, of the
    steps after the resumed one; average.pt is refused as a resume source."""
    settings = {"patches_per_shape": 8, "weight_average_decay": 0.5}  # 12 steps
    train(_config(dataset, tmp_path / "full", **settings), progress=False)
    train(_config(dataset, tmp_path / "part", max_steps=3, **settings), progress=False)
    train(_config(dataset, tmp_path / "part", **settings), resume=tmp_path / "part", progress=False)
    a = torch.load(tmp_path / "full" / AVERAGE_CHECKPOINT, weights_only=True)
    b = torch.load(tmp_path / "part" / AVERAGE_CHECKPOINT, weights_only=True)
    for name, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][name]), name
    assert b["metadata"]["weight_average"]["updates"] == 12

    plain = {"patches_per_shape": 8}
    train(_config(dataset, tmp_path / "late", max_steps=3, **plain), progress=False)
    assert not (tmp_path / "late" / AVERAGE_CHECKPOINT).exists()
    train(_config(dataset, tmp_path / "late", **settings), resume=tmp_path / "late", progress=False)
    late = torch.load(tmp_path / "late" / AVERAGE_CHECKPOINT, weights_only=True)
    assert late["metadata"]["weight_average"]["updates"] == 9
    # the same training as the uninterrupted run (averaging never changes it), another average
    full_last = torch.load(tmp_path / "full" / LAST_CHECKPOINT, weights_only=True)
    late_last = torch.load(tmp_path / "late" / LAST_CHECKPOINT, weights_only=True)
    assert torch.equal(
        full_last["state_dict"]["head.0.0.weight"], late_last["state_dict"]["head.0.0.weight"]
    )
    assert not torch.equal(
        a["state_dict"]["head.0.0.weight"], late["state_dict"]["head.0.0.weight"]
    )
    with pytest.raises(
        ValueError,
        match=r"train: cannot resume from .*average.pt: it holds a weight average "
        r"\(weight_average=\{'decay': 0.5, 'updates': 12\}\), not the weights the run trained; "
        "resume from last.pt or last_state.pt, or pass it as init_checkpoint",
    ):
        train(
            _config(dataset, tmp_path / "again", **settings),
            resume=tmp_path / "full" / AVERAGE_CHECKPOINT,
            progress=False,
        )


def test_resume_from_a_checkpoint_restarts_the_weight_average(dataset, tmp_path):
    """A carried last.pt holds no average: the run resumed from it averages only its own steps
    (5 of 12), and turned off the average leaves the earlier average.pt as it was."""
    settings = {"patches_per_shape": 8, "weight_average_decay": 0.5}
    train(_config(dataset, tmp_path / "part", max_steps=7, **settings), progress=False)
    carried = tmp_path / "carried.pt"
    shutil.copy(tmp_path / "part" / LAST_CHECKPOINT, carried)
    elsewhere = tmp_path / "elsewhere"
    train(_config(dataset, elsewhere, **settings), resume=carried, progress=False)
    average = torch.load(elsewhere / AVERAGE_CHECKPOINT, weights_only=True)["metadata"]
    assert (average["step"], average["weight_average"]["updates"]) == (12, 5)

    before = (tmp_path / "part" / AVERAGE_CHECKPOINT).read_bytes()
    train(
        _config(dataset, tmp_path / "part", patches_per_shape=8),
        resume=tmp_path / "part",
        progress=False,
    )
    assert (tmp_path / "part" / AVERAGE_CHECKPOINT).read_bytes() == before
    assert "average" not in torch.load(tmp_path / "part" / STATE_FILE, weights_only=True)


def test_train_never_overwrites_a_run(dataset, tmp_path):
    config = _config(dataset, tmp_path / "run", max_steps=1)
    train(config, progress=False)
    with pytest.raises(FileExistsError, match="last_state.pt exists: pass resume= to continue"):
        train(config, progress=False)
    # resuming a finished run adds no step and no second validation at the same step
    path = train(config, resume=tmp_path / "run", progress=False)
    meta = torch.load(path, weights_only=True)["metadata"]
    assert meta["step"] == 1 and len(meta["validation_history"]) == 1


def test_cosine_schedule_restarts_with_growing_cycles(dataset, tmp_path):
    """SGDR: cycles of 1 and then 2 epochs (3 and 6 steps), each annealed from the learning rate
    to lr_min and restarted; the rate logged at each step is the one it trained with."""
    config = _config(
        dataset, tmp_path / "run", epochs=3, lr_schedule="cosine", lr_cycle_epochs=1,
        lr_cycle_mult=2, lr_min=1e-5,
    )  # fmt: skip
    train(config, progress=False)
    rates = [float(row["lr"]) for row in _log(tmp_path / "run")]
    top, bottom = config.learning_rate, config.lr_min
    expected = [
        bottom + (top - bottom) * (1 + math.cos(math.pi * t / cycle)) / 2
        for cycle in (3, 6)
        for t in range(cycle)
    ]
    assert rates == pytest.approx(expected, rel=1e-4)


def test_resume_rejects_another_config(dataset, tmp_path):
    train(_config(dataset, tmp_path / "run", max_steps=1), progress=False)
    other = _config(dataset, tmp_path / "run", learning_rate=0.01)
    with pytest.raises(
        ValueError, match=r"cannot resume .*\(learning_rate: saved 0.001, given 0.01\); only \["
    ):
        train(other, resume=tmp_path / "run", progress=False)
    with pytest.raises(FileNotFoundError, match="resume state not found"):
        train(other, resume=tmp_path / "nowhere.pt", progress=False)
    state = torch.load(tmp_path / "run" / STATE_FILE, weights_only=True)
    state["format_version"] = 0
    torch.save(state, tmp_path / "old.pt")
    with pytest.raises(
        ValueError, match=r"train: expected a last_state.pt of format_version \d+, got 0 in .*old"
    ):
        train(other, resume=tmp_path / "old.pt", progress=False)


def test_init_checkpoint_starts_from_its_weights(dataset, tmp_path):
    """A fine-tuning run starts from the given weights (BatchNorm statistics included), not from
    the seeded initialisation, also when it samples its patches otherwise; a checkpoint of
    another network or a missing file is an error."""
    first = train(_config(dataset, tmp_path / "first", max_steps=2), progress=False)
    tuned = _config(dataset, tmp_path / "tuned", init_checkpoint=str(first), learning_rate=1e-12)
    path = train(tuned, progress=False)
    # At a learning rate of 1e-12 the parameters stay those of the first run's checkpoint (the
    # BatchNorm statistics move with the batches, so compare the parameters only).
    start = dict(GraphFit.from_checkpoint(first).named_parameters())
    fresh = dict(GraphFit(tuned.model).named_parameters())
    for name, value in GraphFit.from_checkpoint(path).named_parameters():
        torch.testing.assert_close(value, start[name], rtol=0, atol=1e-9, msg=name)
        assert value.numel() < 4 or not torch.equal(value, fresh[name]), name
    # Another patch sampling keeps the parameters: a run may fine-tune the model to it.
    resampled = _config(
        dataset,
        tmp_path / "resampled",
        init_checkpoint=str(first),
        learning_rate=1e-12,
        patch_neighbors=48,
    )
    resampled_model = GraphFit.from_checkpoint(train(resampled, progress=False))
    assert resampled_model.patch_sampling == PatchSampling(32, 48)
    for name, value in resampled_model.named_parameters():
        torch.testing.assert_close(value, start[name], rtol=0, atol=1e-9, msg=name)
    other = _config(dataset, tmp_path / "other", init_checkpoint=str(first), model="small")
    with pytest.raises(
        ValueError, match=r"init_checkpoint .* holds a model of another architecture"
    ):
        train(other, progress=False)
    missing = _config(dataset, tmp_path / "missing", init_checkpoint=str(tmp_path / "none.pt"))
    with pytest.raises(FileNotFoundError, match=r"train: init_checkpoint not found: .*none\.pt"):
        train(missing, progress=False)


def test_max_hours_stops_after_the_first_step(dataset, tmp_path):
    path = train(_config(dataset, tmp_path / "run", max_hours=1e-9), progress=False)
    meta = torch.load(path, weights_only=True)["metadata"]
    assert meta["step"] == 1 and [e["step"] for e in meta["validation_history"]] == [1]
    assert torch.load(tmp_path / "run" / STATE_FILE, weights_only=True)["step"] == 1
    assert (tmp_path / "run" / BEST_CHECKPOINT).is_file()
    assert len(_log(tmp_path / "run")) == 1


def test_ctrl_c_stops_cleanly_and_twice_interrupts(dataset, tmp_path, monkeypatch):
    handler = signal.getsignal(signal.SIGINT)
    calls = []

    def interrupted_step(*args, signals=1):
        calls.append(1)
        if len(calls) == 2:
            for _ in range(signals):
                signal.raise_signal(signal.SIGINT)
        return training_step(*args)

    monkeypatch.setattr(train_module, "training_step", interrupted_step)
    path = train(_config(dataset, tmp_path / "run"), progress=False)
    assert torch.load(path, weights_only=True)["metadata"]["step"] == 2
    assert signal.getsignal(signal.SIGINT) is handler

    calls.clear()
    monkeypatch.setattr(
        train_module, "training_step", lambda *args: interrupted_step(*args, signals=2)
    )
    with pytest.raises(KeyboardInterrupt):
        train(_config(dataset, tmp_path / "again"), progress=False)
    assert signal.getsignal(signal.SIGINT) is handler


def test_train_restores_threads_and_global_rng(dataset, tmp_path, one_thread):
    torch.set_num_threads(2)  # tiny.toml trains with 1
    torch.manual_seed(7)
    expected = torch.rand(3)
    torch.manual_seed(7)
    train(_config(dataset, tmp_path / "run", max_steps=1), progress=False)
    assert torch.get_num_threads() == 2
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without CUDA")
def test_cuda_unavailable_is_an_error(dataset, tmp_path):
    with pytest.raises(ValueError, match="train: device 'cuda' requested but CUDA is not"):
        train(_config(dataset, tmp_path / "run", device="cuda"), progress=False)
    assert not (tmp_path / "run").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_train_on_cuda(dataset, tmp_path):
    config = _config(dataset, tmp_path / "run", device="cuda", weight_average_decay=0.5)
    path = train(config, progress=False)
    meta = torch.load(path, weights_only=True, map_location="cpu")["metadata"]
    assert meta["device"] == "cuda"
    assert (meta["step"], meta["epoch"], meta["total_steps"]) == (6, 2, 6)  # as on the CPU
    train(config, resume=tmp_path / "run", progress=False)
    for name in (LAST_CHECKPOINT, AVERAGE_CHECKPOINT):  # load on a CPU-only host
        assert GraphFit.from_checkpoint(tmp_path / "run" / name).config == config.model
    average = torch.load(tmp_path / "run" / AVERAGE_CHECKPOINT, weights_only=True)
    assert average["metadata"]["weight_average"]["updates"] == 6


def test_train_rejects_other_configs():
    with pytest.raises(TypeError, match="train: expected a TrainConfig, got dict"):
        train(dict(BASE))


# ---------------------------------------------------------------------------------------------
# Dataset preparation
# ---------------------------------------------------------------------------------------------


def test_prepare_dataset_lists(dataset):
    assert read_shape_list(dataset / "train.txt") == [
        f"sphere_{setting}" for setting in TRAINING_SETTINGS
    ]
    assert read_shape_list(dataset / "validation.txt") == [f"box_{s}" for s in SETTINGS]
    for setting in SETTINGS:
        assert read_shape_list(dataset / f"validation_{setting}.txt") == [f"box_{setting}"]
    info = json.loads((dataset / "dataset.json").read_text())
    assert info["train_meshes"] == ["sphere"] and info["validation_meshes"] == ["box"]
    assert (info["count"], info["eval_count"], info["seed"]) == (POINTS_PER_SHAPE, EVAL_POINTS, 0)
    assert info["validation_setting_lists"]["striped"] == "validation_striped.txt"
    # generate_dataset's own lists cover every mesh
    assert read_shape_list(dataset / "clean.txt") == ["sphere_clean", "box_clean"]
    assert len(read_shape(dataset, "box_noise_med").points) == POINTS_PER_SHAPE


def test_prepare_dataset_errors(mesh_dir, tmp_path):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"validation meshes \['cow'\] are not in .*available"):
        prepare_dataset(mesh_dir, out, ["cow"])
    with pytest.raises(ValueError, match="at least one validation and one training mesh"):
        prepare_dataset(mesh_dir, out, ["box", "sphere"])
    with pytest.raises(ValueError, match="at least one validation and one training mesh"):
        prepare_dataset(mesh_dir, out, [])
    with pytest.raises(ValueError, match="validation_meshes lists a mesh twice"):
        prepare_dataset(mesh_dir, out, ["box", "box"])
    with pytest.raises(TypeError, match="expected validation_meshes to be a list of mesh stems"):
        prepare_dataset(mesh_dir, out, "box")
    with pytest.raises(FileNotFoundError, match="mesh folder not found"):
        prepare_dataset(tmp_path / "none", out, ["box"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no mesh files"):
        prepare_dataset(tmp_path / "empty", out, ["box"])
    assert not out.exists()
    with pytest.raises(ValueError, match=r"disjoint training and validation meshes.*\['a'\]"):
        write_split_lists(out, ["a"], ["a"])
