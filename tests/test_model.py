"""graphfit.nn: the config, the model (CPU forward/backward, invariances, C++ vs reference ops),
checkpoints, and a tiny overfit."""

import dataclasses
import json
import math
import re

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from graphfit.losses import LossConfig, graphfit_loss, sine_loss
from graphfit.nn import GraphFit, GraphFitConfig, GraphFitOutput, save_checkpoint
from graphfit.nn.layers import (
    AdaptiveFusion,
    MultiScaleGraphLayer,
    SpatialTransformer,
)
from graphfit.synthetic import height_field_normals, height_field_patches

# The released model's parameter count, read from the reference code.
PAPER_PARAMETERS = 4_259_336
# Parameters and forward GFLOP per patch documented in the preset docstrings.
# Presets: parameters, GFLOP per patch forward, and the patch size (P) the docstring counts at.
PRESET_SIZES = {
    "paper": (4_259_336, 2.93, 500),
    "small": (939_528, 0.136, 128),
    "tiny": (22_120, 0.00157, 32),
}
TINY = GraphFitConfig.tiny()
TINY_POINTS = 32  # points per patch of configs/tiny.toml


def count_parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def tiny_patches(batch, generator, dtype=torch.float32, noise=0.02):
    """Noisy quadric patches (query first, at the origin) with their exact normals."""
    coefficients = 0.5 * torch.randn(batch, 6, generator=generator, dtype=torch.float64)
    points = height_field_patches(coefficients, TINY_POINTS, generator, noise)
    normals = height_field_normals(coefficients, points[..., 0], points[..., 1])
    return points.to(dtype), normals[:, 0].to(dtype), normals.to(dtype)


def assert_outputs_equal(actual: GraphFitOutput, expected: GraphFitOutput):
    for name, a, e in zip(GraphFitOutput._fields, actual, expected, strict=True):
        assert (a is None) == (e is None), name
        if a is not None:
            assert torch.equal(a, e), name


# --- config ---------------------------------------------------------------------------------


def test_paper_parameter_count():
    assert count_parameters(GraphFit(GraphFitConfig.paper())) == PAPER_PARAMETERS


@pytest.mark.parametrize("preset", sorted(PRESET_SIZES))
def test_preset_sizes_match_docs(preset):
    config = getattr(GraphFitConfig, preset)()
    model = GraphFit(config).eval()
    parameters, gflop, points = PRESET_SIZES[preset]
    assert count_parameters(model) == parameters
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:  # as the model runs for inference
        model.for_inference()(torch.randn(1, points, 3))
    assert counter.get_total_flops() / 1e9 == pytest.approx(gflop, rel=0.01)


@pytest.mark.parametrize("preset", ["paper", "small", "tiny"])
def test_config_round_trip(preset):
    config = getattr(GraphFitConfig, preset)()
    data = config.to_dict()
    assert GraphFitConfig.from_dict(data) == config
    assert GraphFitConfig.from_dict(json.loads(json.dumps(data))) == config
    assert GraphFitConfig.from_dict({}) == GraphFitConfig.paper()


def test_config_normalises_lists_to_tuples():
    config = GraphFitConfig(head_widths=[64, 32])
    assert config.head_widths == (64, 32)
    hash(config)


@pytest.mark.parametrize(
    "changes,error,match",
    [
        ({"k1": 10, "k2": 11}, ValueError, r"expected k2 <= k1 = 10, got k2=11"),
        ({"k2": 0}, ValueError, r"expected k2 >= 1, got k2=0"),
        ({"jet_order": 0}, ValueError, r"expected jet_order >= 1, got jet_order=0"),
        ({"jet_order": 5}, ValueError, r"expected jet_order in \[1, 4\], got jet_order=5"),
        (
            {"point_widths": (64, 0)},
            ValueError,
            r"expected point_widths of positive ints, got point_widths=\(64, 0\)",
        ),
        ({"head_widths": ()}, ValueError, r"expected a non-empty head_widths"),
        ({"global_width": -1}, ValueError, r"expected global_width >= 1, got global_width=-1"),
        (
            {"block2_width": 4},
            ValueError,
            r"expected graph block widths >= gate_reduction = 8, got block2_width=4",
        ),
        ({"weight_floor": 0.0}, ValueError, r"expected a finite weight_floor > 0"),
        ({"use_offsets": 1}, TypeError, r"expected use_offsets to be a bool, got 1"),
        ({"k1": 40.0}, TypeError, r"expected k1 to be an int, got 40.0"),
        ({"stn_conv_widths": 64}, TypeError, r"expected stn_conv_widths to be a tuple of ints"),
    ],
)
def test_config_validation(changes, error, match):
    with pytest.raises(error, match=f"GraphFitConfig: {match}"):
        GraphFitConfig(**changes)


def test_config_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match=r"unknown keys \['k3'\]; valid keys are \["):
        GraphFitConfig.from_dict({"k1": 40, "k3": 10})


def test_layer_argument_errors():
    with pytest.raises(ValueError, match=r"MultiScaleGraphLayer: expected 1 <= k2 <= k1, got k1=4"):
        MultiScaleGraphLayer(8, k1=4, k2=5)
    with pytest.raises(ValueError, match=r"AdaptiveFusion: expected 1 <= reduction <= channels"):
        AdaptiveFusion(4, reduction=8)
    with pytest.raises(ValueError, match=r"expected in_channels=3 for a quaternion output"):
        SpatialTransformer(16, (16,), (), "quaternion")
    with pytest.raises(ValueError, match=r"expected output 'quaternion' or 'matrix', got 'euler'"):
        SpatialTransformer(3, (16,), (), "euler")


# --- forward and backward -------------------------------------------------------------------


@pytest.mark.parametrize("batch,train", [(1, False), (3, True)])
def test_forward_backward_on_cpu(batch, train, generator):
    model = GraphFit(TINY).train(train)
    points, normal, neighbor_normals = tiny_patches(batch, generator)
    output = model(points)
    total, _ = graphfit_loss(output, normal, neighbor_normals, LossConfig())
    total.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None, name
        assert torch.isfinite(parameter.grad).all(), name
        assert parameter.grad.abs().sum() > 0, name


def test_output_shapes_and_invariants(generator):
    model = GraphFit(TINY).eval()
    batch, points = 3, TINY_POINTS
    with torch.no_grad():
        output = model(tiny_patches(batch, generator)[0])
    assert output.normal.shape == (batch, 3)
    assert output.beta.shape == (batch, 10)
    assert output.feature_transform.shape == (batch, 16, 16)
    ones = torch.ones(batch, points)
    torch.testing.assert_close(output.normal.norm(dim=-1), ones[:, 0])
    torch.testing.assert_close(output.neighbor_normals.norm(dim=-1), ones)
    assert (output.weights > TINY.weight_floor).all() and (
        output.weights < 1 + TINY.weight_floor
    ).all()
    assert torch.equal(output.offsets[:, 0], torch.zeros(batch, 3))
    rotation = output.input_transform
    torch.testing.assert_close(
        rotation @ rotation.transpose(1, 2), torch.eye(3).expand(batch, 3, 3)
    )
    torch.testing.assert_close(torch.linalg.det(rotation), ones[:, 0])
    assert torch.equal(output.fitted_order, torch.full((batch,), 3))


def test_normals_are_in_the_patch_frame(generator):
    """The query normal is the jet's normal in the A1 frame rotated back: rotating the fitted jet
    normal n_jet = normalize(-beta_x, -beta_y, 1) by A1^T gives output.normal."""
    model = GraphFit(TINY).eval()
    with torch.no_grad():
        output = model(tiny_patches(2, generator)[0])
    jet_normal = torch.nn.functional.normalize(
        torch.stack([-output.beta[:, 1], -output.beta[:, 2], torch.ones(2)], -1), dim=-1
    )
    back = (jet_normal[:, None, :] @ output.input_transform.transpose(1, 2))[:, 0]
    torch.testing.assert_close(output.normal, back)


def test_switches_off():
    config = dataclasses.replace(
        TINY, use_input_transform=False, use_feature_transform=False, use_offsets=False
    )
    model = GraphFit(config).eval()
    output = model(torch.randn(2, TINY_POINTS, 3))
    assert output.input_transform is None and output.feature_transform is None
    assert torch.equal(output.offsets, torch.zeros(2, TINY_POINTS, 3))
    assert count_parameters(model) < count_parameters(GraphFit(TINY))


def test_eval_is_deterministic(generator):
    model = GraphFit(TINY).eval()
    points = tiny_patches(4, generator)[0]
    with torch.no_grad():
        assert_outputs_equal(model(points), model(points))


def test_batched_equals_one_at_a_time(generator):
    model = GraphFit(TINY).double().eval()
    points = tiny_patches(3, generator, torch.float64)[0]
    with torch.no_grad():
        batched = model(points)
        for b in range(3):
            single = model(points[b : b + 1])
            torch.testing.assert_close(single.normal, batched.normal[b : b + 1])
            torch.testing.assert_close(single.weights, batched.weights[b : b + 1])


def test_permuting_the_neighbours(generator):
    """The network is symmetric in the non-query points: permuting them permutes the per-point
    outputs and leaves the normal unchanged (float64, so that kNN ties do not interfere)."""
    model = GraphFit(TINY).double().eval()
    points = tiny_patches(2, generator, torch.float64)[0]
    order = torch.cat(
        [
            torch.zeros(1, dtype=torch.long),
            1 + torch.randperm(TINY_POINTS - 1, generator=generator),
        ]
    )
    with torch.no_grad():
        output, permuted = model(points), model(points[:, order])
    torch.testing.assert_close(permuted.normal, output.normal, rtol=0, atol=1e-10)
    torch.testing.assert_close(permuted.weights, output.weights[:, order], rtol=0, atol=1e-10)


def test_follows_the_input_device():
    """No tensor is created on a hard-coded device: the model runs on 'meta' (the operators'
    fake kernels), which fails on any stray CPU tensor."""
    model = GraphFit(TINY).to("meta").eval()
    output = model(torch.empty(2, TINY_POINTS, 3, device="meta"))
    assert all(t.device.type == "meta" for t in output if t is not None)


def test_rejects_points_that_are_not_patches():
    model = GraphFit(TINY)
    for shape in ((2, 32, 2), (32, 3)):
        with pytest.raises(
            ValueError,
            match=r"GraphFit: expected points of shape \(B, P, 3\), got " + re.escape(str(shape)),
        ):
            model(torch.randn(*shape))


def test_runs_on_any_patch_size_it_can(generator):
    """The same weights on 20- and 48-point patches (float64): each patch gives the normal it
    gives alone, and a patch of k1 = 12 points runs; fewer than k1, or than the jet's 10
    coefficients (an order-3 jet at k1 = 4), are refused naming the value."""
    model = GraphFit(TINY).double().eval()
    coefficients = 0.5 * torch.randn(3, 6, generator=generator, dtype=torch.float64)
    with torch.no_grad():
        for points in (12, 20, 48):
            patches = height_field_patches(coefficients, points, generator, 0.02)
            output = model(patches)
            assert output.weights.shape == (3, points)
            torch.testing.assert_close(model(patches[1:2]).normal, output.normal[1:2])
            # Untrained weights: no accuracy to bound, but unit normals (no NaN from the fit).
            lengths = torch.linalg.vector_norm(output.normal, dim=-1)
            torch.testing.assert_close(lengths, torch.ones_like(lengths))
    with pytest.raises(
        ValueError,
        match=r"GraphFit: expected patches of at least 12 points \(k1 = 12 and the 10 "
        r"coefficients of an order-3 jet\), got points_per_patch=11",
    ):
        model(torch.randn(2, 11, 3, dtype=torch.float64))
    few = GraphFit(dataclasses.replace(TINY, k1=4, k2=2)).eval()
    with pytest.raises(ValueError, match=r"at least 10 points .* got points_per_patch=9"):
        few(torch.randn(2, 9, 3))


def test_constructor_arguments_are_checked():
    with pytest.raises(TypeError, match=r"GraphFit: expected reference_ops to be a bool, got 1"):
        GraphFit(TINY, reference_ops=1)
    with pytest.raises(
        TypeError,
        match=r"GraphFit: expected patch_sampling as a PatchSampling\(P, K\) or None, "
        r"got \(32, 32\)",
    ):
        GraphFit(TINY, patch_sampling=(32, 32))


def test_rejects_a_config_dict():
    with pytest.raises(TypeError, match="expected a GraphFitConfig .* got dict"):
        GraphFit(TINY.to_dict())


def test_training_batch_of_one_is_refused():
    with pytest.raises(ValueError, match="at least 2 patches in training mode"):
        GraphFit(TINY).train()(torch.randn(1, TINY_POINTS, 3))


def test_cpp_and_reference_ops_agree(generator):
    """Same weights, the C++ operators or their pure-PyTorch twins: same outputs and gradients
    (float64)."""
    model = GraphFit(TINY).double().train()
    reference = GraphFit(TINY, reference_ops=True).double().train()
    reference.load_state_dict(model.state_dict())
    points, normal, neighbor_normals = tiny_patches(3, generator, torch.float64)
    outputs = []
    for net in (model, reference):
        output = net(points)
        graphfit_loss(output, normal, neighbor_normals, LossConfig())[0].backward()
        outputs.append(output)
    for name, actual, expected in zip(GraphFitOutput._fields, *outputs, strict=True):
        torch.testing.assert_close(actual, expected, rtol=1e-8, atol=1e-8, msg=name)
    for (name, p), q in zip(model.named_parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-6, atol=1e-8, msg=name)


def test_cpp_and_reference_ops_agree_in_float32(generator):
    """In float32 the reference solves the jet in float32 and the C++ op in float64: the normals
    still agree within 0.01 degrees (measured: under 0.001)."""
    model = GraphFit(TINY).eval()
    reference = GraphFit(TINY, reference_ops=True).eval()
    reference.load_state_dict(model.state_dict())
    points = tiny_patches(16, generator)[0]
    with torch.no_grad():
        actual, expected = model(points), reference(points)
    torch.testing.assert_close(actual.weights, expected.weights)
    sine = sine_loss(actual.normal.double(), expected.normal.double())
    assert sine.max() < math.sin(math.radians(0.01))


# --- checkpoints ----------------------------------------------------------------------------


def test_checkpoint_round_trip(tmp_path, generator):
    model = GraphFit(TINY)
    model(tiny_patches(4, generator)[0])  # one training-mode call moves the BN running stats
    model.eval()
    path = tmp_path / "model.pt"
    save_checkpoint(path, model, {"epoch": 3, "git": "abc123", "losses": [0.5, 0.4]})
    raw = torch.load(path, weights_only=True)
    assert raw["format_version"] == 2
    assert raw["config"] == TINY.to_dict()
    assert raw["metadata"] == {"epoch": 3, "git": "abc123", "losses": [0.5, 0.4]}
    points = tiny_patches(2, generator)[0]
    with torch.no_grad():
        expected = model(points)
        for source in (path, raw):
            loaded = GraphFit.from_checkpoint(source)
            assert not loaded.training and loaded.config == TINY
            assert_outputs_equal(loaded(points), expected)


def test_checkpoint_errors(tmp_path):
    model = GraphFit(TINY)
    with pytest.raises(TypeError, match=r"in extra\['run'\]\['path'\], got PosixPath"):
        save_checkpoint(tmp_path / "bad.pt", model, {"run": {"path": tmp_path}})
    with pytest.raises(TypeError, match=r"in extra\['torch'\], got TorchVersion"):
        save_checkpoint(tmp_path / "bad.pt", model, {"torch": torch.__version__})
    with pytest.raises(
        TypeError, match=r"save_checkpoint: expected str keys in extra\['steps'\], got 3"
    ):
        save_checkpoint(tmp_path / "bad.pt", model, {"steps": {3: 0.5}})
    assert not (tmp_path / "bad.pt").exists()
    checkpoint = save_checkpoint(tmp_path / "model.pt", model)
    with pytest.raises(ValueError, match=r"expected the keys \['config', 'format_version'"):
        GraphFit.from_checkpoint({"state_dict": checkpoint["state_dict"]})
    lacking = dict(checkpoint, state_dict=dict(list(checkpoint["state_dict"].items())[1:]))
    first_key = next(iter(checkpoint["state_dict"]))
    with pytest.raises(
        ValueError,
        match=r"^GraphFit.from_checkpoint: weights that do not fit its config's model: "
        rf"Error\(s\) in loading state_dict for GraphFit: Missing key\(s\) in state_dict: "
        rf'"{re.escape(first_key)}"',
    ):
        GraphFit.from_checkpoint(lacking)


def test_checkpoint_file_errors_name_the_file(tmp_path):
    path = tmp_path / "model.pt"
    with pytest.raises(FileNotFoundError, match="^GraphFit.from_checkpoint: no such checkpoint: "):
        GraphFit.from_checkpoint(path)
    checkpoint = save_checkpoint(path, GraphFit(TINY))
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])
    unreadable = (
        rf"^GraphFit.from_checkpoint: not a graphfit checkpoint: {re.escape(str(path))} "
        r"\(torch.load cannot read it: \w+; a truncated file, or not one that graphfit saved\)$"
    )
    with pytest.raises(ValueError, match=unreadable):
        GraphFit.from_checkpoint(path)
    torch.save(torch.zeros(3), path)
    with pytest.raises(
        ValueError, match=r"not a graphfit checkpoint: .*model\.pt \(it holds a Tensor"
    ):
        GraphFit.from_checkpoint(path)
    torch.save(dict(checkpoint, format_version=7), path)
    with pytest.raises(
        ValueError,
        match=rf"^GraphFit.from_checkpoint: not a usable graphfit checkpoint: {re.escape(str(path))} "
        r"\(expected format_version in \(1, 2\), got 7\)$",
    ):
        GraphFit.from_checkpoint(path)


# --- training -------------------------------------------------------------------------------


def test_overfits_eight_patches(generator):
    """30 Adam steps on 8 fixed noisy quadric patches: the training loss drops well below its
    start and the normal term far more."""
    model = GraphFit(TINY).train()
    points, normal, neighbor_normals = tiny_patches(8, generator, noise=0.05)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(30):
        total, terms = graphfit_loss(model(points), normal, neighbor_normals, LossConfig())
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        history.append((total.item(), terms["normal"].item()))
    (first_total, first_normal), (last_total, last_normal) = history[0], history[-1]
    assert last_total < 0.6 * first_total
    assert last_normal < 0.35 * first_normal
    with torch.no_grad():
        assert sine_loss(model.train()(points).normal, normal).mean() < 0.35 * first_normal
