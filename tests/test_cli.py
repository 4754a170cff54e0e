"""The graphfit command line: subcommands end to end, checks before any work, one-line errors
with exit code 1, Ctrl-C with exit code 130, and outputs that never lose data."""

import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import graphfit.cli.estimate
import graphfit.cli.evaluate
import graphfit.files
import graphfit.io.npy
from graphfit.cli import main
from graphfit.data import SETTINGS
from graphfit.evaluation import PCPNET_SUFFIXES, evaluate, setting_of_shape
from graphfit.evaluation_report import EvaluationReport
from graphfit.inference import DEFAULT_BATCH_SIZE, estimate_normals
from graphfit.io import read_point_cloud, write_point_cloud
from graphfit.nn import GraphFit
from graphfit.synthetic import sphere_cloud

POINTS = 400
NORMALS = ["x", "y", "z", "nx", "ny", "nz"]


@pytest.fixture
def sphere_points(generator):
    return sphere_cloud(POINTS, generator)[0].numpy()


@pytest.fixture
def sphere_file(tmp_path, sphere_points):
    path = tmp_path / "sphere.xyz"
    write_point_cloud(path, sphere_points)
    return path


def run_estimate(source, output, checkpoint, *options) -> int:
    arguments = ["estimate", *map(str, np.atleast_1d(source)), "-o", str(output)]
    return main([*arguments, "--checkpoint", str(checkpoint), *options, "-q"])


def library_normals(points, checkpoint, **options):
    """What the file should hold: estimate_normals with the model of ``checkpoint``."""
    model = GraphFit.from_checkpoint(checkpoint)
    return estimate_normals(points, model=model, progress=False, **options)


def test_estimate_writes_the_library_normals(tmp_path, tiny_checkpoint, sphere_file):
    output = tmp_path / "sphere.ply"
    code = run_estimate(sphere_file, output, tiny_checkpoint, "--threads", "1")
    assert code == 0
    cloud = read_point_cloud(output)
    assert cloud.points.shape == (POINTS, 3)
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1, atol=1e-5)
    expected = library_normals(read_point_cloud(sphere_file).points, tiny_checkpoint)
    np.testing.assert_allclose(cloud.normals, expected, atol=1e-5)


@pytest.fixture
def no_work(monkeypatch):
    """Makes reading a cloud and estimating normals fail the test: the errors below must come
    before either."""

    def forbidden(*_, **__):
        raise AssertionError("work started before the arguments were checked")

    monkeypatch.setattr(graphfit.cli.estimate, "read_point_cloud", forbidden)
    monkeypatch.setattr(graphfit.files, "read_point_cloud", forbidden)
    monkeypatch.setattr(graphfit.files, "estimate_normals", forbidden)
    monkeypatch.setattr(graphfit.cli.evaluate, "evaluate", forbidden)


ESTIMATE_ERRORS = [
    (["{tmp}/absent.xyz", "-o", "{tmp}/out.ply"], "no such point cloud file: {tmp}/absent.xyz"),
    (
        ["{sphere}", "-o", "{tmp}/out.e57"],
        "cannot write point cloud format '.e57' of {tmp}/out.e57",
    ),
    (["{sphere}", "-o", "{tmp}/out"], "cannot write point cloud format '(no extension)'"),
    (
        ["{sphere}", "-o", "{tmp}/missing/out.ply"],
        "output folder does not exist: {tmp}/missing (for",
    ),
    (["{sphere}", "-o", "{tmp}/missing/"], "output folder does not exist: {tmp}/missing"),
    (
        ["{sphere}", "{tmp}/b.xyz", "-o", "{tmp}/out.ply"],
        "expected an output folder for 2 inputs, got the file name {tmp}/out.ply",
    ),
    (
        ["{sphere}", "{tmp}/scans/sphere.xyz", "-o", "{tmp}/"],
        "would both be written to {tmp}/sphere_normals.xyz",
    ),
    (
        ["{sphere}", "-o", "{sphere}"],
        "output {sphere} is the input {sphere}: choose another output, or pass overwrite (--overwrite)",
    ),
    (["{tmp}/empty", "-o", "{tmp}/"], "no point cloud files (.las, .laz, .ply"),
    (
        ["{tmp}/notes.doc", "-o", "{tmp}/out.ply"],
        "cannot read point cloud format '.doc' of {tmp}/notes.doc",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--checkpoint", "{tmp}/none.pt"],
        "no such checkpoint: {tmp}/none.pt",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--threads", "0"],
        "argument --threads: expected an int >= 1, got '0'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--batch-size", "0"],
        "argument --batch-size: expected an int >= 1, got '0'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--batch-size", "2.5"],
        "argument --batch-size: expected an int >= 1, got '2.5'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--points-per-pass", "0"],
        "argument --points-per-pass: expected an int >= 1, got '0'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--support-passes", "some"],
        "argument --support-passes: expected all or an int >= 1, got 'some'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--frame-flips", "3"],
        "argument --frame-flips: invalid choice: 3 (choose from 1, 2, 4)",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--patch-neighbors", "wide"],
        "argument --patch-neighbors: expected auto, model or an int K >= 1, got 'wide'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--orient", "viewpoint"],
        "--orient viewpoint needs --viewpoint X Y Z or --viewpoint-columns NAMES, got neither",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--viewpoint", "0", "0", "1"],
        "--viewpoint is only used with --orient viewpoint, got --orient None",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--orient", "viewpoint", "--viewpoint", "nan", "0", "1"],
        "expected a finite --viewpoint, got nan 0.0 1.0",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--viewpoint-columns", "sx,sy,sz"],
        "--viewpoint-columns is only used with --orient viewpoint, got --orient None",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--orient", "viewpoint", "--viewpoint-columns", "sx,sy"],
        "argument --viewpoint-columns: expected three distinct comma-separated column names such as sensor_x,sensor_y,sensor_z, got 'sx,sy'",
    ),
    (
        [
            "{sphere}",
            "-o",
            "{tmp}/o.ply",
            "--orient",
            "viewpoint",
            "--viewpoint-columns",
            "sx,sx,sz",
        ],
        "argument --viewpoint-columns: expected three distinct comma-separated column names such as sensor_x,sensor_y,sensor_z, got 'sx,sx,sz'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--orient", "viewpoint", "--viewpoint", "0", "0", "1"]
        + ["--viewpoint-columns", "sx,sy,sz"],
        "argument --viewpoint-columns: not allowed with argument --viewpoint",
    ),
    (
        [
            "{sphere}",
            "-o",
            "{tmp}/o.ply",
            "--orient",
            "viewpoint",
            "--viewpoint-columns",
            "sx,sy,sz",
        ]
        + ["--workers", "2"],
        "--workers, --scheduler, --tile-points and --one-cloud take no --viewpoint-columns",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--orient", "sideways"],
        "argument --orient: invalid choice: 'sideways'",
    ),
    (
        ["{sphere}", "-o", "{tmp}/o.ply", "--columns", "x,y"],
        "argument --columns: expected comma-separated column names such as x,y,z,intensity, got 'x,y'",
    ),
    (
        ["{tmp}/mesh.ply", "-o", "{tmp}/o.ply", "--columns", "x,y,z"],
        "--columns names the columns of text and .npy files only, got {tmp}/mesh.ply",
    ),
]


@pytest.mark.parametrize(("arguments", "message"), ESTIMATE_ERRORS)
def test_estimate_errors_are_one_line_and_come_first(
    tmp_path, sphere_file, tiny_checkpoint, capsys, no_work, arguments, message
):
    (tmp_path / "b.xyz").write_text("1 2 3\n")
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "sphere.xyz").write_text("1 2 3\n")
    (tmp_path / "empty").mkdir()
    (tmp_path / "notes.doc").write_text("")
    (tmp_path / "mesh.ply").write_text("")
    filled = [a.format(tmp=tmp_path, sphere=sphere_file) for a in arguments]
    if "--checkpoint" not in filled:
        filled += ["--checkpoint", str(tiny_checkpoint)]
    assert main(["estimate", *filled, "-q"]) == 1
    error = capsys.readouterr().err
    assert error.startswith("graphfit estimate: error: ")
    assert message.format(tmp=tmp_path, sphere=sphere_file) in error
    assert error.count("\n") == 1
    assert sphere_file.read_text().count("\n") == POINTS + 1  # the input untouched


def test_usage_errors_exit_1_with_one_line(capsys):
    assert main(["estimate"]) == 1
    error = capsys.readouterr().err
    assert error == (
        "graphfit estimate: error: the following arguments are required: INPUT, -o/--output "
        "(see graphfit estimate --help)\n"
    )
    assert main(["sideways"]) == 1
    assert capsys.readouterr().err.startswith("graphfit: error: argument COMMAND: invalid choice")


def test_version_and_plain_help(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"graphfit {graphfit.__version__}"
    assert main(["estimate", "--help"]) == 0
    help_text = capsys.readouterr().out
    assert "Examples:" in help_text and "graphfit estimate scans/*.laz -o out/" in help_text
    assert f"(default: {DEFAULT_BATCH_SIZE})" in help_text  # the real default batch size
    assert "``" not in help_text and ":func:" not in help_text
    assert main(["--help"]) == 0
    assert "``" not in capsys.readouterr().out


def test_prepare_data_writes_the_dataset_and_its_summary(tmp_path, capsys):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for name, mesh in {
        "ball": trimesh.creation.icosphere(subdivisions=2),
        "brick": trimesh.creation.box(),
    }.items():
        mesh.export(meshes / f"{name}.off")
    common = ["prepare-data", str(meshes), "--validation", "brick", "--count", "400"]
    assert main([*common, str(tmp_path / "loud"), "--eval-count", "50"]) == 0
    assert capsys.readouterr().out == (
        f"wrote 6 training and 6 validation shapes to {tmp_path / 'loud'}\n"
    )
    assert (tmp_path / "loud" / "validation.txt").read_text().split() == [
        f"brick_{setting}" for setting in SETTINGS
    ]
    assert main([*common, str(tmp_path / "quiet"), "--eval-count", "50", "-q"]) == 0
    assert capsys.readouterr().out == ""
    assert (tmp_path / "quiet" / "train.txt").read_text().split() == [
        f"ball_{setting}" for setting in SETTINGS
    ]


def test_many_inputs_and_folders(tmp_path, tiny_checkpoint, sphere_points, capsys):
    scans = tmp_path / "scans"
    scans.mkdir()
    write_point_cloud(scans / "a.xyz", sphere_points)
    write_point_cloud(scans / "b.laz", sphere_points)
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.export(str(tmp_path / "ball.off"))
    out = tmp_path / "out"
    out.mkdir()
    arguments = ["estimate", str(scans), str(tmp_path / "ball.off"), "-o", f"{out}/"]
    assert main([*arguments, "--checkpoint", str(tiny_checkpoint)]) == 0
    captured = capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == [
        "a_normals.xyz",
        "b_normals.laz",
        "ball_normals.ply",
    ]
    for name, count in (("a_normals.xyz", POINTS), ("b_normals.laz", POINTS)):
        cloud = read_point_cloud(out / name)
        assert len(cloud) == count
        # On the coordinates as the file stores them (LAZ rounds them to its scale).
        expected = library_normals(cloud.points, tiny_checkpoint)
        np.testing.assert_allclose(cloud.normals, expected, atol=1e-5)
    assert len(read_point_cloud(out / "ball_normals.ply").faces) == len(mesh.faces)
    lines = captured.out.splitlines()
    assert len(lines) == 3
    assert f"a.xyz -> {out}/a_normals.xyz: 400 points, patches of " in lines[0]
    assert "neighbours (auto), " in lines[0] and "normals/s" in lines[0]  # one pass: no count
    assert "%|" in captured.err  # the progress bar is shown without -q


def test_curvatures_and_columns(tmp_path, tiny_checkpoint, sphere_points):
    source = tmp_path / "scan.csv"
    rows = [f"{x!r},{y!r},{z!r},{i}" for i, (x, y, z) in enumerate(sphere_points.tolist())]
    source.write_text("\n".join(rows) + "\n")
    output = tmp_path / "scan_out.csv"
    options = ("--columns", "x,y,z,intensity", "--curvatures")
    assert run_estimate(source, output, tiny_checkpoint, *options) == 0
    lines = output.read_text().splitlines()
    assert all(line.startswith(row + ",") for line, row in zip(lines, rows, strict=True))
    cloud = read_point_cloud(output, columns=["x", "y", "z", "intensity", *NORMALS[3:], "k1", "k2"])
    np.testing.assert_array_equal(cloud.points, sphere_points)
    assert (cloud.attributes["k1"] >= cloud.attributes["k2"]).all()
    normals, curvatures = library_normals(sphere_points, tiny_checkpoint, return_curvatures=True)
    np.testing.assert_allclose(cloud.normals, normals, atol=1e-5)
    written = np.column_stack([cloud.attributes["k1"], cloud.attributes["k2"]])
    np.testing.assert_allclose(written, curvatures, rtol=1e-5, atol=1e-5)


def test_overwrite(tmp_path, tiny_checkpoint, sphere_file):
    assert run_estimate(sphere_file, sphere_file, tiny_checkpoint) == 1
    assert read_point_cloud(sphere_file).normals is None
    assert run_estimate(sphere_file, sphere_file, tiny_checkpoint, "--overwrite") == 0
    assert read_point_cloud(sphere_file).normals.shape == (POINTS, 3)


def test_ctrl_c_exits_130_and_keeps_the_old_output(
    tmp_path, tiny_checkpoint, sphere_file, capsys, monkeypatch
):
    output = tmp_path / "out.npy"
    np.save(output, np.zeros((2, 3)))
    old = output.read_bytes()

    def interrupted_save(file, array, **_):
        file.write(b"\x93NUMPY a partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(graphfit.io.npy.np, "save", interrupted_save)
    assert run_estimate(sphere_file, output, tiny_checkpoint) == 130
    assert capsys.readouterr().err == "graphfit estimate: interrupted\n"
    assert output.read_bytes() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npy", "sphere.xyz", "tiny.pt"]


def test_module_entry_point_interrupt(tmp_path, sphere_file):
    """A real SIGINT to a running ``python -m graphfit``: one line, exit code 130."""
    script = (
        "import os, signal, time, graphfit.files as e\n"
        # as in a terminal, whatever this test's parent did (a background job ignores SIGINT)
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        # the signal arrives at some later bytecode: wait for it where the work would be
        "def stop(*_, **__): os.kill(os.getpid(), signal.SIGINT); time.sleep(60)\n"
        "e.estimate_normals = stop\n"
        "from graphfit.cli import main\n"
        f"raise SystemExit(main(['estimate', {str(sphere_file)!r}, '-o', "
        f"{str(tmp_path / 'o.ply')!r}, '-q']))\n"
    )
    completed = subprocess.run(
        [sys.executable, "-P", "-c", script], capture_output=True, text=True, check=False
    )
    assert completed.returncode == 130 and completed.stderr == "graphfit estimate: interrupted\n"
    assert not (tmp_path / "o.ply").exists()


@pytest.mark.parametrize(
    ("patched", "message"),
    [
        ("graphfit.cli.main", "graphfit: interrupted\n"),  # while the command line imports
        ("graphfit.files.estimate_normals", "graphfit estimate: interrupted\n"),
    ],
)
def test_module_entry_point_interrupt_inside_eval(tmp_path, sphere_file, patched, message):
    """A KeyboardInterrupt that escapes an ``eval`` of a string (as a Ctrl-C during a
    ``collections.namedtuple`` does) is remembered by CPython even once caught, and at the end
    of ``python -m`` ends the process by SIGINT (exit status -2): still 130. ``sitecustomize``
    patches the command line before ``-m`` runs it, as no argument of ``-m`` could."""
    module, name = patched.rsplit(".", 1)
    (tmp_path / "sitecustomize.py").write_text(
        f"import {module}\n"
        f"{module}.{name} = lambda *_, **__: eval('(_ for _ in ()).throw(KeyboardInterrupt)')\n"
    )
    arguments = ["estimate", str(sphere_file), "-o", str(tmp_path / "o.ply"), "-q"]
    completed = subprocess.run(
        [sys.executable, "-P", "-m", "graphfit", *arguments],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "PYTHONPATH": str(tmp_path)},
    )
    assert (completed.returncode, completed.stderr) == (130, message)
    assert not (tmp_path / "o.ply").exists()


# Ctrl-C at any moment of a real ``graphfit`` process. The moments are told by what the child
# has loaded (Linux's /proc/PID/maps), not by fixed delays, which a loaded machine would shift:
# torch's library alone (the command line's imports, before graphfit.cli.main runs), the
# operator library too (the rest of those imports), and a while later (the command at work).
_TORCH_LIBRARY = "libtorch_cpu"
_OPERATOR_LIBRARY = "/graphfit/_C."
# After the operator library is loaded: the remaining imports take under a second here, then
# the estimate begins.
_WORK_SECONDS = 3.0
_POLL_SECONDS = 0.005
# A cloud that the shipped model takes far longer than that to do on one thread (25 s here, at
# 650 normals/s), so that the signal comes while it works.
_SLOW_POINTS = 16_000


def _mapped(pid: int) -> str:
    """The files a running process has mapped (empty once it has exited)."""
    try:
        return Path(f"/proc/{pid}/maps").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return ""


def _wait_until_mapped(child: subprocess.Popen, library: str) -> str:
    while library not in (maps := _mapped(child.pid)):
        assert child.poll() is None, child.communicate()
        time.sleep(_POLL_SECONDS)
    return maps


def _default_sigint() -> None:
    """In the child before exec: SIGINT to its default action, so that Python installs its
    KeyboardInterrupt handler. A child of a background job (as CI and this project's runs
    start pytest) inherits an ignored SIGINT, and Python leaves an ignored SIGINT ignored; a
    console script's code cannot be changed to restore it, as the test above does."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _console_script() -> str:
    script = shutil.which("graphfit", path=sysconfig.get_path("scripts"))
    if script is None:
        pytest.skip("no graphfit console script beside this interpreter")
    return script


@pytest.mark.skipif(not Path("/proc/self/maps").is_file(), reason="needs Linux's /proc/PID/maps")
@pytest.mark.parametrize("entry", ["python -m graphfit", "console script"])
@pytest.mark.parametrize(
    ("moment", "message"),
    [
        ("importing torch", "graphfit: interrupted\n"),
        ("importing graphfit", "graphfit: interrupted\n"),
        ("estimating", "graphfit estimate: interrupted\n"),
    ],
)
def test_ctrl_c_at_any_moment_is_one_line_and_exit_130(tmp_path, generator, entry, moment, message):
    source = tmp_path / "scan.xyz"
    write_point_cloud(source, sphere_cloud(_SLOW_POINTS, generator)[0].numpy())
    out = tmp_path / "out"
    out.mkdir()
    command = [sys.executable, "-P", "-m", "graphfit"]
    if entry == "console script":
        command = [_console_script()]
    arguments = ["estimate", str(source), "-o", str(out / "o.ply"), "--threads", "1", "-q"]
    child = subprocess.Popen(
        [*command, *arguments],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=_default_sigint,
    )
    try:
        maps = _wait_until_mapped(child, _TORCH_LIBRARY)
        if moment == "importing torch":
            assert _OPERATOR_LIBRARY not in maps  # the signal comes before graphfit._C loads
        else:
            _wait_until_mapped(child, _OPERATOR_LIBRARY)
        if moment == "estimating":
            time.sleep(_WORK_SECONDS)
        assert child.poll() is None  # still running when the signal is sent
        child.send_signal(signal.SIGINT)
        stdout, stderr = child.communicate(timeout=60)
    finally:
        child.kill()
    assert (child.returncode, stderr, stdout) == (130, message, "")
    assert list(out.iterdir()) == []  # no output, not even a temporary file


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("truncate", r"not a graphfit checkpoint: .*tiny\.pt \(torch\.load cannot read it"),
        ("random", r"not a graphfit checkpoint: .*tiny\.pt \(torch\.load cannot read it"),
        ("tensor", r"not a graphfit checkpoint: .*tiny\.pt \(it holds a Tensor, not the dict"),
        (
            "missing key",
            r"not a usable graphfit checkpoint: .*Missing key\(s\) in state_dict: \"head\.[^\"]+\"",
        ),
    ],
)
def test_bad_checkpoints(tmp_path, tiny_checkpoint, sphere_file, capsys, damage, message):
    data = tiny_checkpoint.read_bytes()
    if damage == "truncate":
        tiny_checkpoint.write_bytes(data[: len(data) // 2])
    elif damage == "random":
        tiny_checkpoint.write_bytes(np.random.default_rng(0).bytes(4096))
    elif damage == "tensor":
        torch.save(torch.zeros(3), tiny_checkpoint)
    else:
        checkpoint = torch.load(tiny_checkpoint, weights_only=True)
        del checkpoint["state_dict"][
            next(k for k in checkpoint["state_dict"] if k.startswith("head."))
        ]
        torch.save(checkpoint, tiny_checkpoint)
    assert run_estimate(sphere_file, tmp_path / "o.ply", tiny_checkpoint) == 1
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "weights_only" not in error
    assert re.search(message, error), error


def test_estimate_with_orientation(tmp_path, tiny_checkpoint, sphere_file):
    output = tmp_path / "sphere.ply"
    code = run_estimate(
        sphere_file, output, tiny_checkpoint, "--orient", "viewpoint", "--viewpoint", "0", "0", "0"
    )
    assert code == 0
    cloud = read_point_cloud(output)
    assert (np.einsum("ij,ij->i", cloud.normals, cloud.points) <= 0).all()


def _sensor_positions(points: np.ndarray) -> np.ndarray:
    """(N, 3) per-point viewpoints on a unit sphere's points: outside it for the upper half,
    its centre for the lower half, so that no single viewpoint orients like them."""
    outside = 3.0 * points
    return np.where(points[:, 2:] > 0, outside, 0.0)


def _write_with_sensors(folder, container: str, points: np.ndarray, sensors: np.ndarray):
    """A file of ``points`` with their ``sensors`` (both (N, 3)) as three more columns; returns
    (path, the estimate options that name the columns)."""
    if container == "text":  # headerless: --columns names the columns
        source = folder / "scan.xyz"
        np.savetxt(source, np.hstack([points, sensors]))
        return source, ("--columns", "x,y,z,sx,sy,sz", "--viewpoint-columns", "sx,sy,sz")
    if container == "ply":  # vertex properties, as Paris-Lille-3D names them
        from plyfile import PlyData, PlyElement

        names = ["x", "y", "z", "x_origin", "y_origin", "z_origin"]
        vertex = np.rec.fromarrays(np.hstack([points, sensors]).T, names=names)
        source = folder / "scan.ply"
        PlyData([PlyElement.describe(vertex, "vertex")]).write(str(source))
        return source, ("--viewpoint-columns", "x_origin,y_origin,z_origin")
    import laspy  # extra dimensions of a LAS file

    names = ["SensorX", "SensorY", "SensorZ"]
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams(name, "f8") for name in names])
    header.scales, header.offsets = [1e-6] * 3, [0.0] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    for name, values in zip(names, sensors.T, strict=True):
        las[name] = values
    source = folder / "scan.las"
    las.write(str(source))
    return source, ("--viewpoint-columns", ",".join(names))


@pytest.mark.parametrize("container", ["text", "ply", "las"])
def test_estimate_with_viewpoint_columns(tmp_path, tiny_checkpoint, sphere_points, container):
    """Each normal faces its own point's sensor position, read from columns of the input."""
    sensors = _sensor_positions(sphere_points)
    source, options = _write_with_sensors(tmp_path, container, sphere_points, sensors)
    output = tmp_path / "out.ply"
    assert run_estimate(source, output, tiny_checkpoint, "--orient", "viewpoint", *options) == 0
    written = read_point_cloud(output)
    np.testing.assert_allclose(written.points, sphere_points, atol=1e-6)  # LAS: its scale
    assert (np.einsum("ij,ij->i", written.normals, sensors - written.points) >= 0).all()
    upper = sphere_points[:, 2] > 0
    assert upper.any() and (~upper).any()  # both halves: outward and inward normals
    outward = np.einsum("ij,ij->i", written.normals, written.points)  # (N,)
    assert (outward[upper] > 0).all() and (outward[~upper] < 0).all()


@pytest.mark.parametrize(
    ("table", "message"),
    [
        (
            "x y z sx sy\n",
            "{source}: viewpoint columns sx,sy,sz: no column 'sz' (its columns besides x, y, z "
            "and normals: sx, sy)",
        ),
        (
            "x y z sx sy sz\n",
            "{source}: viewpoint columns sx,sy,sz: expected finite viewpoints, got "
            "[0.0, nan, 1.0] at row 2",
        ),
        (
            "structured",
            "{source}: viewpoint columns sx,sy,sz: expected one number per point in column "
            "'sz', got dtype <U4 of shape (400,)",
        ),
    ],
)
def test_viewpoint_columns_errors_come_before_the_estimate(
    tmp_path, tiny_checkpoint, sphere_points, capsys, monkeypatch, table, message
):
    """A file whose viewpoint columns are missing, not numbers or not finite is refused once read,
    before its normals are computed, naming the file, the argument and the value."""

    def forbidden(*_, **__):
        raise AssertionError("the normals were computed before the viewpoints were checked")

    monkeypatch.setattr(graphfit.files, "estimate_normals", forbidden)
    monkeypatch.setattr(graphfit.files, "patch_sampling", forbidden)
    sensors = np.zeros((POINTS, 3)) + [0.0, 0.0, 1.0]
    sensors[2, 1] = np.nan
    if table == "structured":
        source = tmp_path / "scan.npy"
        fields = [(name, "f8") for name in ("x", "y", "z", "sx", "sy")] + [("sz", "U4")]
        array = np.zeros(POINTS, dtype=fields)
        for i, name in enumerate("xyz"):
            array[name] = sphere_points[:, i]
        array["sz"] = "high"
        np.save(source, array)
    else:
        source = tmp_path / "scan.csv"
        columns = len(table.split())
        rows = np.hstack([sphere_points, sensors])[:, :columns]
        np.savetxt(source, rows, delimiter=",", header=",".join(table.split()), comments="")
    output = tmp_path / "out.ply"
    assert (
        run_estimate(
            source,
            output,
            tiny_checkpoint,
            "--orient",
            "viewpoint",
            "--viewpoint-columns",
            "sx,sy,sz",
        )
        == 1
    )
    error = capsys.readouterr().err
    assert error == f"graphfit estimate: error: {message.format(source=source)}\n"
    assert not output.exists()


def test_viewpoint_columns_of_every_input_are_checked_before_the_first_estimate(
    tmp_path, tiny_checkpoint, sphere_points, capsys, monkeypatch
):
    def forbidden(*_, **__):
        raise AssertionError("an estimate began before every input's viewpoints were checked")

    monkeypatch.setattr(graphfit.files, "estimate_normals", forbidden)
    monkeypatch.setattr(graphfit.files, "patch_sampling", forbidden)
    scans = tmp_path / "scans"
    scans.mkdir()
    sensors = _sensor_positions(sphere_points)
    np.savetxt(scans / "a.xyz", np.hstack([sphere_points, sensors]))
    sensors[POINTS - 1] = np.inf
    np.savetxt(scans / "b.xyz", np.hstack([sphere_points, sensors]))
    out = tmp_path / "out"
    out.mkdir()
    options = ("--columns", "x,y,z,sx,sy,sz", "--orient", "viewpoint")
    code = run_estimate(
        scans, f"{out}/", tiny_checkpoint, *options, "--viewpoint-columns", "sx,sy,sz"
    )
    assert code == 1
    bad = sensors[POINTS - 1].tolist()
    assert capsys.readouterr().err == (
        f"graphfit estimate: error: {scans / 'b.xyz'}: viewpoint columns sx,sy,sz: expected "
        f"finite viewpoints, got {bad} at row {POINTS - 1}\n"
    )
    assert list(out.iterdir()) == []


@pytest.mark.parametrize(
    ("flag", "value", "option"),
    [
        ("--points-per-pass", "4", {"points_per_pass": 4}),
        ("--patch-neighbors", "64", {"patch_neighbors": 64}),
    ],
)
def test_estimate_options_reach_estimate_normals(
    tmp_path, tiny_checkpoint, sphere_file, flag, value, option
):
    """The file holds the normals of estimate_normals with the option, which differ from those
    of the defaults (one pass per point, automatic patches)."""
    output = tmp_path / "normals.ply"
    assert run_estimate(sphere_file, output, tiny_checkpoint, flag, value) == 0
    written = read_point_cloud(output)
    model = GraphFit.from_checkpoint(tiny_checkpoint)
    expected = estimate_normals(written.points, model=model, progress=False, **option)
    default = estimate_normals(written.points, model=model, progress=False)
    np.testing.assert_allclose(written.normals, expected, atol=1e-5)
    assert np.abs(np.einsum("ij,ij->i", written.normals, default)).min() < 0.999


def test_estimate_support_passes_reach_estimate_normals(
    tmp_path, tiny_checkpoint, sphere_file, capsys
):
    """The tiny model's 32 points from 96 neighbours: three passes by default, one with
    --support-passes 1; each file holds the library's normals for its option, and the summary
    line tells the passes."""
    written = {}
    for passes in ("all", "1"):
        output = tmp_path / f"passes_{passes}.ply"
        options = ("--patch-neighbors", "96", "--support-passes", passes)
        assert run_estimate(sphere_file, output, tiny_checkpoint, *options) == 0
        written[passes] = read_point_cloud(output)
        expected = library_normals(
            written[passes].points,
            tiny_checkpoint,
            patch_neighbors=96,
            support_passes=passes if passes == "all" else int(passes),
        )
        np.testing.assert_allclose(written[passes].normals, expected, atol=1e-5)
    alignment = np.einsum("ij,ij->i", written["all"].normals, written["1"].normals)
    assert np.abs(alignment).min() < 0.999
    capsys.readouterr()
    arguments = [str(sphere_file), "-o", str(tmp_path / "shown.ply"), "--patch-neighbors", "96"]
    assert main(["estimate", *arguments, "--checkpoint", str(tiny_checkpoint)]) == 0
    line = capsys.readouterr().out
    assert "patches of 32 points from 96 neighbours in 3 interleaved passes, " in line


def test_estimate_frame_flips_reach_estimate_normals(
    tmp_path, tiny_checkpoint, sphere_file, capsys
):
    """--frame-flips 4: the file holds the library's normals with four flips, and the summary
    line tells them with the passes."""
    output = tmp_path / "flips.ply"
    options = ("--patch-neighbors", "96", "--frame-flips", "4", "-q")
    assert run_estimate(sphere_file, output, tiny_checkpoint, *options) == 0
    written = read_point_cloud(output)
    expected = library_normals(written.points, tiny_checkpoint, patch_neighbors=96, frame_flips=4)
    np.testing.assert_allclose(written.normals, expected, atol=1e-5)
    one = library_normals(written.points, tiny_checkpoint, patch_neighbors=96)
    assert np.abs(np.einsum("ij,ij->i", written.normals, one)).min() < 0.999
    capsys.readouterr()
    arguments = [str(sphere_file), "-o", str(tmp_path / "shown.ply"), "--frame-flips", "2"]
    arguments += ["--patch-neighbors", "96", "--checkpoint", str(tiny_checkpoint)]
    assert main(["estimate", *arguments]) == 0
    line = capsys.readouterr().out
    assert "from 96 neighbours in 3 interleaved passes x 2 frame flips, " in line


def test_estimate_in_bfloat16_is_close_to_float32(tmp_path, tiny_checkpoint, sphere_file):
    normals = []
    for precision in ("float32", "bfloat16"):
        output = tmp_path / f"{precision}.ply"
        assert run_estimate(sphere_file, output, tiny_checkpoint, "--precision", precision) == 0
        normals.append(read_point_cloud(output).normals)
    alignment = np.abs(np.einsum("ij,ij->i", *normals))
    assert alignment.min() > np.cos(np.radians(1.0))  # within a degree
    assert not np.array_equal(*normals)  # and --precision was heard: bfloat16 rounds them


def test_module_entry_point():
    completed = subprocess.run(
        [sys.executable, "-P", "-m", "graphfit", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert completed.returncode == 0 and "estimate" in completed.stdout


def _two_shapes(root, generator, names=("ball_clean", "ball_noise_low")):
    from graphfit.data.pcpnet import write_shape, write_shape_list

    points, normals = sphere_cloud(800, generator)
    noisy = points + 0.002 * torch.randn(points.shape, generator=generator, dtype=points.dtype)
    for name, cloud in zip(names, (points, noisy), strict=True):
        write_shape(root, name, cloud.numpy(), normals.numpy(), eval_indices=np.arange(100))
    write_shape_list(root / "list.txt", names)


def test_evaluate_classical_only(tmp_path, generator, capsys):
    _two_shapes(tmp_path, generator)
    report = tmp_path / "report.json"
    arguments = ["--data", str(tmp_path), "--list", str(tmp_path / "list.txt")]
    code = main(["evaluate", *arguments, "--max-eval-points", "40", "--json", str(report), "-q"])
    assert code == 0 and report.is_file()
    table = capsys.readouterr().out
    assert "best classical" in table and "noise_low" in table
    written = EvaluationReport.from_json(report)
    assert not written.has_model  # no --checkpoint: the classical estimators only
    expected = evaluate(tmp_path, tmp_path / "list.txt", max_eval_points=40, progress=False)
    assert written.keys == expected.keys
    for key in expected.keys:
        assert written.average(key).rmse == pytest.approx(expected.average(key).rmse)


@pytest.mark.parametrize(
    ("name", "setting"),
    [
        ("fandisk100k", "clean"),
        ("Cup34100k_noise_white_1.00e-02", "noise_low"),
        ("fandisk100k_noise_white_5.00e-02", "noise_med"),
        ("star_smooth100k_noise_white_1.00e-01", "noise_high"),
        ("boxunion2100k_ddist_minmax", "gradient"),
        ("pipe100k_ddist_minmax_layers", "striped"),
    ],
)
def test_pcpnet_names_tell_their_setting(name, setting):
    assert setting_of_shape(name) == setting
    assert set(PCPNET_SUFFIXES.values()) <= {
        "noise_low",
        "noise_med",
        "noise_high",
        "gradient",
        "striped",
    }


def test_unknown_pcpnet_level_is_refused():
    with pytest.raises(
        ValueError,
        match=r"cannot tell the setting of shape 'fandisk100k_noise_white_2\.00e-02': expected .* a PCPNet name",
    ):
        setting_of_shape("fandisk100k_noise_white_2.00e-02")


def test_evaluate_pcpnet_names_and_a_list_inside_data(tmp_path, generator, capsys, monkeypatch):
    data = tmp_path / "pcpnet"
    _two_shapes(data, generator, names=("fandisk100k", "fandisk100k_noise_white_1.00e-02"))
    monkeypatch.chdir(tmp_path)  # list.txt is not here but in --data
    code = main(
        ["evaluate", "--data", str(data), "--list", "list.txt", "--max-eval-points", "20", "-q"]
    )
    assert code == 0
    header = capsys.readouterr().out.splitlines()[0].split()
    assert header == ["clean", "noise_low", "average"]


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (
            ["--json", "{tmp}/missing/report.json"],
            "output folder does not exist: {tmp}/missing (for {tmp}/missing/report.json)",
        ),
        (
            ["--json", "{tmp}/report.txt"],
            "cannot write report format '.txt' of {tmp}/report.txt; expected one of .json",
        ),
        (["--list", "absent.txt"], "shape list not found: absent.txt (nor {tmp}/absent.txt)"),
        (["--max-eval-points", "0"], "argument --max-eval-points: expected an int >= 1, got '0'"),
        (["--checkpoint", "{tmp}/none.pt"], "no such checkpoint: {tmp}/none.pt"),
    ],
)
def test_evaluate_errors_come_before_the_evaluation(
    tmp_path, generator, capsys, no_work, arguments, message
):
    _two_shapes(tmp_path, generator)
    filled = [a.format(tmp=tmp_path) for a in arguments]
    base = ["--data", str(tmp_path)] + (
        [] if "--list" in filled else ["--list", str(tmp_path / "list.txt")]
    )
    assert main(["evaluate", *base, *filled, "-q"]) == 1
    error = capsys.readouterr().err
    assert error.startswith("graphfit evaluate: error: ") and error.count("\n") == 1
    assert message.format(tmp=tmp_path) in error


def test_evaluate_read_only_json_folder(tmp_path, generator, capsys, no_work, monkeypatch):
    _two_shapes(tmp_path, generator)
    monkeypatch.setattr("graphfit.io.os.access", lambda *_: False)  # as for a non-root user
    arguments = ["--data", str(tmp_path), "--list", str(tmp_path / "list.txt")]
    assert main(["evaluate", *arguments, "--json", str(tmp_path / "r.json"), "-q"]) == 1
    assert f"output folder is not writable: {tmp_path}" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("flags", "options", "without"),
    [
        (["--patch-neighbors", "48"], {"patch_neighbors": 48}, {}),
        (
            ["--patch-neighbors", "96", "--support-passes", "1"],
            {"patch_neighbors": 96, "support_passes": 1},
            {"patch_neighbors": 96},
        ),
        (["--frame-flips", "4"], {"frame_flips": 4}, {}),
    ],
)
def test_evaluate_options_reach_evaluate(
    tmp_path, generator, tiny_checkpoint, flags, options, without
):
    """--patch-neighbors, --support-passes and --frame-flips reach graphfit.evaluate: the
    written report's model score is the library's with the same options, not the one without
    them (automatic patches; all three passes of 32 points from 96 neighbours; one flip)."""
    from graphfit.data.pcpnet import write_shape, write_shape_list
    from graphfit.evaluation import MODEL_KEY, EvaluationReport, evaluate

    points, normals = sphere_cloud(800, generator)
    write_shape(tmp_path, "ball_clean", points.numpy(), normals.numpy(), eval_indices=np.arange(60))
    write_shape_list(tmp_path / "list.txt", ["ball_clean"])
    report = tmp_path / "report.json"
    arguments = ["--data", str(tmp_path), "--list", str(tmp_path / "list.txt"), "--checkpoint"]
    code = main(["evaluate", *arguments, str(tiny_checkpoint), *flags, "--json", str(report), "-q"])
    assert code == 0
    model = GraphFit.from_checkpoint(tiny_checkpoint)

    def library(**chosen) -> float:
        result = evaluate(tmp_path, ["ball_clean"], model=model, progress=False, **chosen)
        return result.average(MODEL_KEY).rmse

    written = EvaluationReport.from_json(report).average(MODEL_KEY).rmse
    assert written == library(**options)
    assert abs(written - library(**without)) > 1e-3


@pytest.mark.parametrize(
    ("rows", "options", "message"),
    [
        ("1 2 3\nnan 2 3\n4 5 6\n", (), "expected finite points, got [nan, 2.0, 3.0] at row 1"),
        (None, ("--points-per-pass", "100000"), "expected points_per_pass in [1, "),
    ],
)
def test_estimation_errors_name_the_file(
    tmp_path, tiny_checkpoint, sphere_file, capsys, rows, options, message
):
    source = sphere_file
    if rows is not None:
        source = tmp_path / "bad.xyz"
        source.write_text(rows)
    output = tmp_path / "out.ply"
    assert run_estimate(source, output, tiny_checkpoint, *options) == 1
    error = capsys.readouterr().err
    assert error.startswith(f"graphfit estimate: error: {source}: graphfit.") and message in error
    assert not output.exists()


def test_columns_refused_for_a_folder_of_ply_files(
    tmp_path, tiny_checkpoint, sphere_points, capsys, no_work
):
    scans = tmp_path / "scans"
    scans.mkdir()
    write_point_cloud(scans / "a.ply", sphere_points)
    assert run_estimate(scans, f"{tmp_path}/", tiny_checkpoint, "--columns", "x,y,z") == 1
    message = f"--columns names the columns of text and .npy files only, got {scans / 'a.ply'}"
    assert message in capsys.readouterr().err
