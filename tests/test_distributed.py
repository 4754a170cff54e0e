"""graphfit.distributed: tiles with halos on a 2-worker LocalCluster equal one call, survive a
killed worker and an interrupted run, and write every file they can."""

import os
import re
import signal
import struct
import sys
from pathlib import Path

import laspy
import numpy as np
import pytest
import torch

import graphfit
from graphfit.metrics import angle_errors_deg
from graphfit.nn import GraphFit, GraphFitConfig, PatchSampling, save_checkpoint
from graphfit.synthetic import sphere_cloud

distributed = pytest.importorskip("dask.distributed")
import cloudpickle  # noqa: E402  (a dependency of dask.distributed)

import graphfit.distributed as gd  # noqa: E402  (after the skip: it needs dask)
from graphfit.distributed.sources import open_source  # noqa: E402

# The bound on the angle between tiled and single-call normals, degrees (tiles round
# their coordinates as the single call does: measured <= 1e-5 on smooth clouds).
SAME_NORMAL_DEG = 1e-4
# Points per tile of the small test clouds: >= 8 tiles each.
TILE_POINTS = 300


@pytest.fixture(scope="module")
def client():
    # The workers cannot import this test module (pytest imports it by path): send the
    # functions it defines to them by value.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        distributed.Client(cluster) as own,
    ):
        yield own


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A tiny random-initialised model (32 points from 32 neighbours), saved for the workers."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny.pt"
    model = GraphFit(GraphFitConfig.tiny(), patch_sampling=PatchSampling(32, 32))
    save_checkpoint(path, model.eval())
    return path


@pytest.fixture(scope="module")
def model(checkpoint) -> GraphFit:
    return GraphFit.from_checkpoint(checkpoint)


def ellipsoid(count: int, seed: int = 0) -> np.ndarray:
    """Points on an ellipsoid far from the origin (scan-like coordinates)."""
    points, _ = sphere_cloud(count, torch.Generator().manual_seed(seed))
    return points.numpy() * np.array([1.0, 0.8, 0.5]) + np.array([4.2e3, -7e2, 30.0])


def single_call(points, model, **kwargs):
    return graphfit.estimate_normals(points, model=model, progress=False, **kwargs)


def write_las(path: Path, points: np.ndarray, compress: bool = False) -> None:
    """A LAS/LAZ file with an intensity per point (an attribute the output must keep)."""
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = points.min(0)
    header.scales = np.full(3, 1e-6)
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.T
    las.intensity = np.arange(len(points)) % 65536
    las.write(str(path), do_compress=compress)


def read_las(path: Path):
    las = laspy.read(str(path))
    points = np.stack([las.x, las.y, las.z], 1)
    normals = np.stack([las[name] for name in ("NormalX", "NormalY", "NormalZ")], 1)
    return las, points, normals.astype(np.float64)


def test_tiles_equal_one_call_for_an_array(client, checkpoint, model, capsys):
    points = ellipsoid(3000)
    expected, expected_curvatures = single_call(points, model, return_curvatures=True)
    normals, curvatures = gd.estimate_normals(
        points, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=True,
        return_curvatures=True,
    )  # fmt: skip
    tiles = re.search(r"3,000 points, (\d+) tiles", capsys.readouterr().out)
    assert tiles and int(tiles.group(1)) >= 8
    assert normals.shape == (3000, 3) and normals.dtype == np.float64
    assert angle_errors_deg(normals, expected).max() <= SAME_NORMAL_DEG
    np.testing.assert_allclose(curvatures, expected_curvatures, rtol=1e-4, atol=1e-3)
    # a tensor, float32, and a subset with repeats: the type, dtype and rows of one call
    tensor = torch.from_numpy(points.astype(np.float32))
    indices = np.array([7, 2999, 7, 0])
    subset = gd.estimate_normals(
        tensor, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
        indices=indices,
    )  # fmt: skip
    assert isinstance(subset, torch.Tensor) and subset.dtype == torch.float32
    reference = single_call(tensor, model, indices=indices)
    assert angle_errors_deg(subset.double(), reference.double()).max() <= SAME_NORMAL_DEG


def test_the_cloud_is_split_into_at_least_eight_tiles_and_summarised(
    client, checkpoint, tmp_path, capsys
):
    path = tmp_path / "cloud.npy"
    np.save(path, ellipsoid(3000))
    summary = gd.estimate_files([path], tmp_path / "out", client=client, tile_points=TILE_POINTS,
                                model=checkpoint, output_format="npy", progress=True)  # fmt: skip
    assert summary.tiles >= 8 and summary.points == 3000 and summary.tiles_reused == 0
    assert summary.tile_points == 3000 and 0 < summary.halo_overhead < 10  # halos
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith("graphfit.distributed: 3,000 points, ") and "normals/s" in line


def quantised_sheet(steps: int) -> np.ndarray:
    """3000 points of a wavy sheet 1 unit across, on a grid of 1/steps (as LAS scales make
    coordinates), far from the origin."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 1, (3000, 2))
    points = np.column_stack([xy, 0.1 * np.sin(3 * xy[:, 0])])
    return np.round(points * steps) / steps + np.array([512.0, 256.0, 0.0])


def test_las_like_quantised_coordinates_equal_one_call(client, checkpoint, model):
    """A 1/8192 grid: about 150 steps between neighbours, like millimetres in an aerial scan."""
    points = quantised_sheet(8192)
    normals = gd.estimate_normals(points, client=client, tile_points=TILE_POINTS, model=checkpoint,
                                  progress=False)  # fmt: skip
    assert angle_errors_deg(normals, single_call(points, model)).max() <= SAME_NORMAL_DEG


def test_ties_at_the_kth_distance_are_the_same_in_tiles(client, checkpoint, model):
    """Two grid steps between neighbours: a third of the nearest distances tie. The C++ kNN
    keeps, among points tied at a patch's K-th distance, the lowest indices, whatever order its
    tree visits them in, and a tile keeps the cloud's order, so tiles take the same patches as
    one call (before, nanoflann's traversal decided: 0.1-50 degrees apart)."""
    points = quantised_sheet(128)
    nearest = np.sort(np.linalg.norm(points[:200, None] - points[None], axis=-1), axis=1)[:, :32]
    assert (np.diff(nearest, axis=1) == 0).mean() > 0.3
    normals = gd.estimate_normals(points, client=client, tile_points=TILE_POINTS, model=checkpoint,
                                  progress=False)  # fmt: skip
    assert angle_errors_deg(normals, single_call(points, model)).max() <= SAME_NORMAL_DEG


def test_a_work_folder_resumes_an_array_and_is_left_empty(client, checkpoint, model, tmp_path):
    """estimate_normals with work_dir: the tiles of a finished run, then nothing, are left."""
    points = ellipsoid(1500, seed=17)
    work = tmp_path / "work"
    normals = gd.estimate_normals(points, client=client, tile_points=TILE_POINTS,
                                  model=checkpoint, progress=False, work_dir=work)  # fmt: skip
    assert angle_errors_deg(normals, single_call(points, model)).max() <= SAME_NORMAL_DEG
    assert list(work.iterdir()) == []
    mapped_path = tmp_path / "mapped.npy"
    np.save(mapped_path, points)
    mapped = np.load(mapped_path, mmap_mode="r")
    again = gd.estimate_normals(mapped, client=client, tile_points=TILE_POINTS,
                                model=checkpoint, progress=False, work_dir=work)  # fmt: skip
    np.testing.assert_array_equal(again, normals)
    assert list(work.iterdir()) == []
    from graphfit.distributed.estimate import _points_file

    assert _points_file(mapped, work) == mapped_path  # the workers map the file, no copy
    assert _points_file(np.load(mapped_path), work).parent == work  # in memory: a copy


def test_viewpoint_and_direction_orientation_are_exact_in_tiles(client, checkpoint, model):
    points = ellipsoid(2000, seed=1)
    viewpoint = np.array([4.2e3, -7e2, 40.0])
    expected = single_call(points, model, orient="viewpoint", viewpoint=viewpoint)
    normals = gd.estimate_normals(
        points, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
        orient="viewpoint", viewpoint=viewpoint,
    )  # fmt: skip
    assert np.degrees(np.arccos(np.clip((normals * expected).sum(1), -1, 1))).max() < 1e-3
    # a viewpoint per point (a scanner's trajectory), with curvatures that flip along
    viewpoints = points + np.random.default_rng(4).normal(size=points.shape)
    expected, expected_curvatures = single_call(points, model, orient="viewpoint",
                                                viewpoint=viewpoints, return_curvatures=True)  # fmt: skip
    normals, curvatures = gd.estimate_normals(
        points, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
        orient="viewpoint", viewpoint=viewpoints, return_curvatures=True,
    )  # fmt: skip
    assert np.degrees(np.arccos(np.clip((normals * expected).sum(1), -1, 1))).max() < 1e-3
    np.testing.assert_allclose(curvatures, expected_curvatures, rtol=1e-4, atol=1e-3)
    direction = np.array([1.0, 2.0, 0.5])
    expected = single_call(points, model, orient="direction", direction=direction)
    normals = gd.estimate_normals(
        points, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
        orient="direction", direction=direction,
    )  # fmt: skip
    assert np.degrees(np.arccos(np.clip((normals * expected).sum(1), -1, 1))).max() < 1e-3


def test_mst_orientation_agrees_with_one_mst(client, checkpoint, model):
    """Tiles oriented alone, then made to agree through their shared neighbours: the same signs
    as one MST over the whole cloud (outward on the closed ellipsoid), up to a bound."""
    points = ellipsoid(3000, seed=2)
    expected = single_call(points, model, orient="mst")
    normals = gd.estimate_normals(
        points, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
        orient="mst",
    )  # fmt: skip
    agreement = ((normals * expected).sum(1) > 0).mean()
    assert agreement >= 0.99
    outward = ((normals * (points - points.mean(0))).sum(1) > 0).mean()
    assert outward >= 0.99


def test_mst_orientation_of_an_open_terrain_agrees_with_one_mst(client, checkpoint, model):
    """An open height field: one MST orients it upwards (towards the default direction), the
    tiles agree with it, and with an explicit direction too."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 1, (3000, 2))
    points = np.column_stack([xy, 0.1 * np.sin(4 * xy[:, 0]) * np.cos(3 * xy[:, 1])])
    for direction in (None, (0.0, 0.0, -1.0)):
        expected = single_call(points, model, orient="mst", direction=direction)
        normals = gd.estimate_normals(
            points, client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
            orient="mst", direction=direction,
        )  # fmt: skip
        assert ((normals * expected).sum(1) > 0).mean() >= 0.99
        facing = normals[:, 2] if direction is None else -normals[:, 2]
        assert (facing > 0).mean() >= 0.99


def test_two_files_equal_one_call_each_and_keep_their_attributes(
    client, checkpoint, model, tmp_path
):
    first, second = ellipsoid(2500, seed=3), ellipsoid(2500, seed=4) + 10.0
    write_las(tmp_path / "a.laz", first, compress=True)
    ply_points = second.astype(np.float32)
    vertex = np.empty(len(second), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1")])
    for axis, name in enumerate("xyz"):
        vertex[name] = ply_points[:, axis]
    vertex["red"] = np.arange(len(second)) % 256
    from plyfile import PlyData, PlyElement

    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "b.ply"))
    out = tmp_path / "out"
    summary = gd.estimate_files([tmp_path / "a.laz", tmp_path / "b.ply"], out, client=client,
                                tile_points=TILE_POINTS, model=checkpoint, progress=False)  # fmt: skip
    assert summary.outputs == [out / "a.laz", out / "b.ply"] and summary.tiles >= 16  # 8 each
    las, las_points, las_normals = read_las(out / "a.laz")
    source_points = read_las_points(tmp_path / "a.laz")
    np.testing.assert_array_equal(las_points, source_points)
    np.testing.assert_array_equal(las.intensity, np.arange(2500) % 65536)
    # float32 storage of the normals: 1e-7 radians
    assert angle_errors_deg(las_normals, single_call(source_points, model)).max() <= 1e-3
    ply = PlyData.read(str(out / "b.ply"))["vertex"]
    np.testing.assert_array_equal(ply["red"], vertex["red"])
    ply_normals = np.stack([ply[name] for name in ("nx", "ny", "nz")], 1).astype(np.float64)
    expected = single_call(ply_points.astype(np.float64), model)
    assert angle_errors_deg(ply_normals, expected).max() <= 1e-3
    assert not any(name.startswith(".graphfit-work") for name in os.listdir(out))


def read_las_points(path: Path) -> np.ndarray:
    las = laspy.read(str(path))
    return np.stack([las.x, las.y, las.z], 1)


def test_a_sparse_region_needs_a_wider_halo_and_still_gives_the_same_normals(
    client, checkpoint, model, tmp_path
):
    """A dense wavy sheet with a sparse strip: the first halo (sized on the dense part) is too
    narrow there, those points are computed again from a wider one, with the same result."""
    rng = np.random.default_rng(0)
    dense = rng.uniform([0, 0], [1, 1], (3000, 2))
    sparse = rng.uniform([1, 0], [3, 1], (150, 2))
    xy = np.concatenate([dense, sparse])
    points = np.column_stack([xy, 0.05 * np.sin(4 * xy[:, 0]) * np.cos(3 * xy[:, 1])])
    path = tmp_path / "sheet.npy"
    np.save(path, points)
    summary = gd.estimate_files([path], tmp_path / "out", client=client, tile_points=TILE_POINTS,
                                model=checkpoint, output_format="npy", progress=False)  # fmt: skip
    assert summary.recomputed > 0
    normals = np.load(tmp_path / "out" / "sheet.npy")[:, 3:]
    assert angle_errors_deg(normals, single_call(points, model)).max() <= SAME_NORMAL_DEG


def restore_tile_normals():
    """Undoes a test's wrapper of the tile task in a worker."""
    import graphfit.distributed.runner as runner
    import graphfit.distributed.tiles as tiles

    runner.tile_normals = tiles.tile_normals


def test_duplicated_points_whose_neighbours_coincide_grow_a_halo_of_zero(client, checkpoint, model):
    """Every point 40 times: the first halo (a percentile of K-th neighbour distances) is 0,
    and still the tiles finish with the single call's normals."""
    points = np.repeat(ellipsoid(100, seed=13), 40, axis=0)
    normals = gd.estimate_normals(points, client=client, tile_points=TILE_POINTS, model=checkpoint,
                                  progress=False, patch_neighbors=16)  # fmt: skip
    assert angle_errors_deg(normals, single_call(points, model, patch_neighbors=16)).max() <= (
        SAME_NORMAL_DEG
    )


def test_a_killed_worker_is_replaced_and_its_tile_recomputed(client, checkpoint, model, tmp_path):
    """The third tile a worker starts kills its process (once: a marker file); the nanny starts
    a new worker, the scheduler reruns the tile, the output is complete and the same."""
    marker = tmp_path / "killed"

    def install_killer(marker=str(marker)):
        import graphfit.distributed.runner as runner

        original = runner.tile_normals

        def killing(job):
            if job.tile.number == 2 and not os.path.exists(marker):
                open(marker, "w").close()
                os.kill(os.getpid(), signal.SIGKILL)
            return original(job)

        runner.tile_normals = killing

    client.run(install_killer)
    points = ellipsoid(3000, seed=5)
    path = tmp_path / "cloud.npy"
    np.save(path, points)
    try:
        gd.estimate_files([path], tmp_path / "out", client=client, tile_points=TILE_POINTS,
                          model=checkpoint, output_format="npy", progress=False)  # fmt: skip
    finally:
        client.run(restore_tile_normals)
    assert marker.exists()
    normals = np.load(tmp_path / "out" / "cloud.npy")[:, 3:]
    assert angle_errors_deg(normals, single_call(points, model)).max() <= SAME_NORMAL_DEG


def test_an_interrupted_run_resumes_and_skips_the_finished_tiles(
    client, checkpoint, model, tmp_path
):
    def install_failure():
        import graphfit.distributed.runner as runner

        original = runner.tile_normals

        def failing(job):
            if job.tile.number == 5:
                raise RuntimeError("interrupted")
            return original(job)

        runner.tile_normals = failing

    points = ellipsoid(3000, seed=6)
    path = tmp_path / "cloud.npy"
    np.save(path, points)
    arguments = dict(client=client, tile_points=TILE_POINTS, model=checkpoint,
                     output_format="npy", progress=False)  # fmt: skip
    client.run(install_failure)
    try:
        with pytest.raises(RuntimeError, match="interrupted"):
            gd.estimate_files([path], tmp_path / "out", **arguments)
    finally:
        client.run(restore_tile_normals)
    assert not (tmp_path / "out" / "cloud.npy").exists()
    summary = gd.estimate_files([path], tmp_path / "out", **arguments)
    assert 0 < summary.tiles_reused < summary.tiles
    normals = np.load(tmp_path / "out" / "cloud.npy")[:, 3:]
    assert angle_errors_deg(normals, single_call(points, model)).max() <= SAME_NORMAL_DEG


def test_an_unreadable_file_is_named_and_the_others_are_written(client, checkpoint, tmp_path):
    np.save(tmp_path / "good.npy", ellipsoid(1000, seed=7))
    write_las(tmp_path / "good.las", ellipsoid(1000, seed=8))
    (tmp_path / "broken.laz").write_bytes(b"not a LAS file at all" * 10)
    inputs = [tmp_path / "good.npy", tmp_path / "broken.laz", tmp_path / "good.las"]
    with pytest.raises(
        ValueError,
        match=r"graphfit.distributed.estimate_files: 1 of 3 inputs failed \(the other outputs "
        r"are complete\): .*broken.laz: graphfit.distributed: could not read .*broken.laz",
    ):
        gd.estimate_files(inputs, tmp_path / "out", client=client, tile_points=TILE_POINTS,
                          model=checkpoint, progress=False)  # fmt: skip
    assert np.load(tmp_path / "out" / "good.npy").shape == (1000, 6)
    assert read_las(tmp_path / "out" / "good.las")[1].shape == (1000, 3)
    assert not (tmp_path / "out" / "broken.laz").exists()


def test_named_outputs_of_another_las_flavour_or_npy(client, checkpoint, model, tmp_path):
    points = ellipsoid(1000, seed=11)
    write_las(tmp_path / "scan.las", points)
    pairs = [(tmp_path / "scan.las", tmp_path / "scan_normals.laz")]
    summary = gd.estimate_file_pairs(pairs, client=client, tile_points=TILE_POINTS,
                                     model=checkpoint, progress=False)  # fmt: skip
    assert summary.outputs == [tmp_path / "scan_normals.laz"] and summary.tiles >= 2
    las, _, normals = read_las(tmp_path / "scan_normals.laz")
    assert las.header.are_points_compressed
    expected = single_call(read_las_points(tmp_path / "scan.las"), model)
    assert angle_errors_deg(normals, expected).max() <= 1e-3
    gd.estimate_file_pairs([(tmp_path / "scan.las", tmp_path / "scan.npy")], client=client,
                           tile_points=TILE_POINTS, model=checkpoint, progress=False)  # fmt: skip
    table = np.load(tmp_path / "scan.npy")
    np.testing.assert_array_equal(table[:, :3], read_las_points(tmp_path / "scan.las"))
    assert angle_errors_deg(table[:, 3:], expected).max() <= 1e-3


def test_a_file_corrupt_after_its_header_is_named_and_the_others_are_written(
    client, checkpoint, tmp_path
):
    write_las(tmp_path / "whole.las", ellipsoid(1000, seed=15))
    write_las(tmp_path / "cut.las", ellipsoid(1000, seed=16))
    data = (tmp_path / "cut.las").read_bytes()
    (tmp_path / "cut.las").write_bytes(data[: len(data) // 2])  # the header promises 1000 points
    with pytest.raises(
        ValueError,
        match=r"estimate_files: 1 of 2 inputs failed \(the other outputs are complete\): "
        r".*cut.las: graphfit.distributed: could not read .*cut.las: ",
    ):
        gd.estimate_files([tmp_path / "cut.las", tmp_path / "whole.las"], tmp_path / "out",
                          client=client, tile_points=TILE_POINTS, model=checkpoint,
                          progress=False)  # fmt: skip
    assert read_las(tmp_path / "out" / "whole.las")[1].shape == (1000, 3)
    assert not (tmp_path / "out" / "cut.las").exists()


def test_curvatures_are_written_as_graphfit_io_writes_them(client, checkpoint, model, tmp_path):
    points = ellipsoid(1500, seed=18)
    write_las(tmp_path / "scan.las", points)
    np.save(tmp_path / "scan_points.npy", points)
    gd.estimate_files([tmp_path / "scan.las", tmp_path / "scan_points.npy"], tmp_path / "out",
                      client=client, tile_points=TILE_POINTS, model=checkpoint, progress=False,
                      curvatures=True)  # fmt: skip
    las_points = read_las_points(tmp_path / "scan.las")
    expected_normals, expected = single_call(las_points, model, return_curvatures=True)
    las = laspy.read(str(tmp_path / "out" / "scan.las"))
    k1, k2 = np.asarray(las["K1"], dtype=np.float64), np.asarray(las["K2"], dtype=np.float64)
    np.testing.assert_allclose(np.column_stack([k1, k2]), expected, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(las["Curvature"]), (k1 + k2) / 2, rtol=1e-6, atol=1e-6)
    table = np.load(tmp_path / "out" / "scan_points.npy")
    assert table.shape == (1500, 8)  # x y z nx ny nz k1 k2
    normals, curvatures = single_call(points, model, return_curvatures=True)
    assert angle_errors_deg(table[:, 3:6], normals).max() <= SAME_NORMAL_DEG
    np.testing.assert_allclose(table[:, 6:], curvatures, rtol=1e-6, atol=1e-6)


def test_an_empty_file_gives_an_empty_output(client, checkpoint, tmp_path):
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    summary = gd.estimate_files([tmp_path / "empty.npy"], tmp_path / "out", client=client,
                                model=checkpoint, progress=False)  # fmt: skip
    assert summary.points == 0 and np.load(tmp_path / "out" / "empty.npy").shape == (0, 6)


# Byte offset of "Max X" (then "Min X") in a LAS 1.2 public header block.
LAS_MAX_X_OFFSET = 179


def test_a_las_header_whose_bounds_hide_points_is_an_error(client, checkpoint, tmp_path):
    """Two files as one cloud, the first with a header that claims a tenth of its extent: the
    tiles that miss its points make the run fail, naming the files, instead of zeros."""
    points = ellipsoid(3000, seed=19)
    order = np.argsort(points[:, 0])
    write_las(tmp_path / "a.las", points[order[:1500]])
    write_las(tmp_path / "b.las", points[order[1500:]])
    data = bytearray((tmp_path / "a.las").read_bytes())
    max_x, min_x = struct.unpack_from("<2d", data, LAS_MAX_X_OFFSET)
    struct.pack_into("<d", data, LAS_MAX_X_OFFSET, min_x + 0.1 * (max_x - min_x))
    (tmp_path / "a.las").write_bytes(bytes(data))
    assert laspy.open(str(tmp_path / "a.las")).header.maxs[0] < max_x
    with pytest.raises(
        ValueError,
        match=r"graphfit.distributed: the tiles computed [\d,]+ of the 3,000 points of .*a.las, "
        r".*b.las: do the files' header bounds hold all their points\?",
    ):
        gd.estimate_cloud([tmp_path / "a.las", tmp_path / "b.las"], client=client,
                          tile_points=TILE_POINTS, model=checkpoint, progress=False)  # fmt: skip


def test_npy_outputs_keep_every_column(client, checkpoint, model, tmp_path):
    table = np.column_stack([ellipsoid(1000, seed=9), np.arange(1000.0)])  # x y z + a column
    np.save(tmp_path / "wide.npy", table)
    gd.estimate_files([tmp_path / "wide.npy"], tmp_path / "out", client=client,
                      tile_points=TILE_POINTS, model=checkpoint, progress=False)  # fmt: skip
    written = np.load(tmp_path / "out" / "wide.npy")
    assert written.shape == (1000, 7)
    np.testing.assert_array_equal(written[:, :4], table)
    np.testing.assert_allclose(np.linalg.norm(written[:, 4:], axis=1), 1, atol=1e-6)
    reference = single_call(table[:, :3], model)  # the normals of one call, in the new columns
    assert angle_errors_deg(written[:, 4:], reference).max() <= SAME_NORMAL_DEG


def test_one_cloud_from_several_files_equals_one_call_on_their_concatenation(
    client, checkpoint, model, tmp_path
):
    points = ellipsoid(3000, seed=10)
    order = np.argsort(points[:, 0])  # two halves of the scan, as survey tiles are
    parts = [points[order[:1500]], points[order[1500:]]]
    for number, part in enumerate(parts):
        np.save(tmp_path / f"part{number}.npy", part)
    normals = gd.estimate_cloud([tmp_path / "part0.npy", tmp_path / "part1.npy"], client=client,
                                tile_points=TILE_POINTS, model=checkpoint, progress=False)  # fmt: skip
    expected = single_call(np.concatenate(parts), model)
    assert angle_errors_deg(normals, expected).max() <= SAME_NORMAL_DEG


def test_survey_tiles_as_one_cloud_are_written_each_from_its_part(
    client, checkpoint, model, tmp_path
):
    """Two LAS files that split one scan: with one_cloud, each output has the normals of one
    call on the whole scan, its border points included (neighbours across the files)."""
    points = ellipsoid(3000, seed=14)
    order = np.argsort(points[:, 0])
    paths = [tmp_path / "west.las", tmp_path / "east.las"]
    write_las(paths[0], points[order[:1500]])
    write_las(paths[1], points[order[1500:]])
    scan = np.concatenate([read_las_points(path) for path in paths])
    summary = gd.estimate_files(paths, tmp_path / "out", client=client, tile_points=TILE_POINTS,
                                model=checkpoint, progress=False, one_cloud=True)  # fmt: skip
    assert summary.points == 3000 and summary.tiles >= 8
    normals = np.concatenate([read_las(tmp_path / "out" / path.name)[2] for path in paths])
    assert angle_errors_deg(normals, single_call(scan, model)).max() <= 1e-3  # float32 in LAS
    assert not any(name.startswith(".graphfit-work") for name in os.listdir(tmp_path / "out"))


def test_import_graphfit_does_not_import_dask():
    code = "import sys, graphfit; sys.exit('dask' in sys.modules or 'graphfit.distributed' in sys.modules)"
    assert os.system(f'{sys.executable} -P -c "{code}"') == 0


def test_a_missing_dask_is_named(monkeypatch):
    from graphfit.distributed import runner

    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    with pytest.raises(
        ImportError,
        match=r"graphfit.distributed needs dask.distributed: pip install 'graphfit\[distributed\]'",
    ):
        with runner.connected(None, "test"):
            pass


ARRAY = ellipsoid(500)


# fmt: off
@pytest.mark.parametrize(
    "points, kwargs, error, message",
    [
        ([[0.0, 0.0, 0.0]], {}, TypeError, "expected points as a numpy array or a torch tensor, got list"),
        (ARRAY.astype(np.int64), {}, TypeError, r"expected points of a float dtype \(float32 or float64\), got int64"),
        (ARRAY[:, :2], {}, ValueError, r"expected points of shape \(N, 3\), got \(500, 2\)"),
        (np.vstack([ARRAY, [[np.nan, 0, 0]]]), {}, ValueError, r"expected finite points, got \[nan, 0.0, 0.0\] at row 500"),
        (ARRAY, {"points_per_pass": 4}, ValueError, r"expected points_per_pass = 1 \(its greedy cover .*\), got 4"),
        (ARRAY, {"tile_points": 0}, ValueError, "expected tile_points >= 1, got 0"),
        (ARRAY, {"batch_size": 0}, ValueError, "expected batch_size >= 1, got 0"),
        (ARRAY, {"orient": "up"}, ValueError, r"expected orient None or one of \('viewpoint', 'direction', 'mst'\), got 'up'"),
        (ARRAY, {"orient": "viewpoint"}, ValueError, r"orient='viewpoint' needs viewpoint=\(x, y, z\), got None"),
        (ARRAY, {"viewpoint": (0, 0, 1)}, ValueError, "viewpoint is only used with orient='viewpoint', got orient=None"),
        (ARRAY, {"orient": "viewpoint", "viewpoint": np.zeros((7, 3))}, ValueError, r"expected viewpoint of shape \(3,\) or \(500, 3\) \(one per point\), got shape \(7, 3\)"),
        (ARRAY, {"orient": "direction", "direction": (0, 0, 0)}, ValueError, r"expected a finite non-zero direction, got \[0.0, 0.0, 0.0\]"),
        (ARRAY, {"precision": "half"}, ValueError, r"expected precision in \('auto', 'float32', 'bfloat16'\), got 'half'"),
        (ARRAY, {"client": 2.0}, TypeError, "expected client as None, a number of local workers, a dask.distributed.Client or a scheduler address such as 'tcp://host:8786', got float"),
        (ARRAY, {"client": 0}, ValueError, "expected at least 1 local worker, got client=0"),
        (ARRAY, {"model": GraphFit(GraphFitConfig.tiny())}, TypeError, r"expected model as a checkpoint path \(each worker loads it once; .*\) or None, got a GraphFit instance"),
        (ARRAY, {"model": 3}, TypeError, "expected model as a checkpoint path or None, got 3"),
        (ARRAY, {"model": "/nonexistent/model.pt"}, FileNotFoundError, "no such checkpoint file: /nonexistent/model.pt"),
        (ARRAY, {"indices": np.zeros((2, 2), dtype=int)}, ValueError, r"expected indices as a 1-D integer array, got shape \(2, 2\) and dtype int64"),
        (ARRAY, {"indices": [0, 500]}, ValueError, r"expected indices in \[0, 500\), got 500"),
    ],
)
# fmt: on
def test_estimate_normals_errors(client, points, kwargs, error, message):
    kwargs.setdefault("client", client)
    with pytest.raises(error, match="graphfit.distributed.estimate_normals: " + message):
        gd.estimate_normals(points, progress=False, **kwargs)


def test_file_errors(client, tmp_path):
    np.save(tmp_path / "a.npy", ARRAY)
    owner = "graphfit.distributed.estimate_files: "
    with pytest.raises(
        ValueError, match=owner + r"expected output_format in \('same', 'npy'\), got 'las'"
    ):
        gd.estimate_files([tmp_path / "a.npy"], tmp_path, client=client, output_format="las")
    with pytest.raises(
        ValueError, match=owner + r"the output .*a.npy of .*a.npy would overwrite an input"
    ):
        gd.estimate_files([tmp_path / "a.npy"], tmp_path, client=client)
    (tmp_path / "other").mkdir()
    np.save(tmp_path / "other" / "a.npy", ARRAY)
    with pytest.raises(ValueError, match=owner + "expected inputs with distinct output names, got"):
        gd.estimate_files(
            [tmp_path / "a.npy", tmp_path / "other" / "a.npy"], tmp_path / "out", client=client
        )
    with pytest.raises(ValueError, match=owner + "expected at least one input file, got none"):
        gd.estimate_files([], tmp_path / "out", client=client)
    pairs = "graphfit.distributed.estimate_file_pairs: "
    with pytest.raises(ValueError, match=pairs + r"expected the output .*a.ply of .*a.npy in the input's format or .npy, got '.ply'"):  # fmt: skip
        gd.estimate_file_pairs([(tmp_path / "a.npy", tmp_path / "a.ply")], client=client)
    with pytest.raises(ValueError, match=pairs + "expected at least one input file, got none"):
        gd.estimate_file_pairs([], client=client)
    with pytest.raises(ValueError, match=r"graphfit.distributed.estimate_cloud: expected one viewpoint of shape \(3,\) \(per-point viewpoints: graphfit.distributed.estimate_normals\), got shape \(500, 3\)"):  # fmt: skip
        gd.estimate_cloud([tmp_path / "a.npy"], client=client, orient="viewpoint", viewpoint=ARRAY)
    with pytest.raises(TypeError, match="graphfit.distributed.estimate_cloud: expected tile_points as an int, got 2.5"):  # fmt: skip
        gd.estimate_cloud([tmp_path / "a.npy"], client=client, tile_points=2.5)


@pytest.mark.parametrize("extension", [".csv", ".xyz", ".ply", ".npy"])
def test_sources_read_every_format_of_the_single_call_with_whole_file_or_mapped_reads(
    tmp_path, extension
):
    from graphfit.distributed.sources import iterate_chunks
    from graphfit.io import PointCloud, write_point_cloud

    path = tmp_path / f"cloud{extension}"
    write_point_cloud(path, PointCloud(ARRAY))
    source = open_source(path)
    assert (source.kind, source.count) == ("npy" if extension == ".npy" else "whole", len(ARRAY))
    np.testing.assert_allclose(source.lower, ARRAY.min(0), rtol=0, atol=1e-6)
    np.testing.assert_allclose(source.upper, ARRAY.max(0), rtol=0, atol=1e-6)
    read = np.concatenate([points for _, points in iterate_chunks(source)])
    np.testing.assert_allclose(read, ARRAY, rtol=0, atol=1e-6)


def test_source_errors(tmp_path):
    with pytest.raises(
        ValueError,
        match=r"graphfit.distributed: unsupported point cloud format '.obj' of .*a.obj; expected one of .las, .laz, .npy",
    ):
        open_source(tmp_path / "a.obj")
    with pytest.raises(
        FileNotFoundError, match="graphfit.distributed: no such point cloud file: .*missing.npy"
    ):
        open_source(tmp_path / "missing.npy")
    np.save(tmp_path / "flat.npy", np.zeros((4, 2)))
    with pytest.raises(
        ValueError,
        match=r"graphfit.distributed: could not read .*flat.npy: expected an \(N, 3\) \(or wider\) float array, got shape \(4, 2\) and dtype float64",
    ):
        open_source(tmp_path / "flat.npy")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(ValueError, match="graphfit.distributed: could not read .*bad.ply: "):
        open_source(tmp_path / "bad.ply")
    np.save(tmp_path / "nan.npy", np.vstack([ARRAY, [[0, np.inf, 0]]]))
    with pytest.raises(
        ValueError,
        match=r"graphfit.distributed: could not read .*nan.npy: expected finite points, got \[0.0, inf, 0.0\] at row 500",
    ):
        open_source(tmp_path / "nan.npy")


def test_cli_estimate_in_tiles_on_a_scheduler(client, checkpoint, model, tmp_path, capsys):
    from graphfit.cli import main

    points = ellipsoid(2000, seed=12)
    np.save(tmp_path / "scan.npy", points)
    (tmp_path / "out").mkdir()
    address = client.scheduler.address
    code = main(["estimate", str(tmp_path / "scan.npy"), "-o", str(tmp_path / "out") + "/",
                 "--scheduler", address, "--tile-points", str(TILE_POINTS),
                 "--checkpoint", str(checkpoint), "--one-cloud"])  # fmt: skip
    assert code == 0
    assert "graphfit.distributed: 2,000 points, " in capsys.readouterr().out
    table = np.load(tmp_path / "out" / "scan_normals.npy")
    np.testing.assert_array_equal(table[:, :3], points)
    assert angle_errors_deg(table[:, 3:], single_call(points, model)).max() <= SAME_NORMAL_DEG
    code = main(["estimate", str(tmp_path / "scan.npy"), "-o", str(tmp_path / "out") + "/",
                 "--overwrite", "--workers", "2", "--columns", "x,y,z", "--points-per-pass", "4",
                 "--support-passes", "1", "--frame-flips", "4"])  # fmt: skip
    assert code == 1
    assert capsys.readouterr().err.strip() == (
        "graphfit estimate: error: --workers, --scheduler, --tile-points and --one-cloud take "
        "no --columns, --points-per-pass 4, --support-passes 1, --frame-flips 4"
    )


@pytest.mark.parametrize(
    ("noise", "expected"),
    [(0.0, PatchSampling(24, 24)), (0.004, PatchSampling(32, 32)), (0.02, PatchSampling(32, 96))],
)
def test_the_automatic_patches_of_a_big_cloud_are_chosen_from_whole_tiles(
    checkpoint, model, tmp_path, noise, expected
):
    """A cloud above SAMPLE_POINTS: the choice made on whole tiles (at the cloud's density) is
    the single call's, clean, mildly and strongly noisy (the model's P = 32: 3P/4 from 3P/4, P
    from P, P from 3P)."""
    from graphfit.distributed.tiles import SAMPLE_POINTS, choose_sampling
    from graphfit.distributed.tiling import cell_counts, make_grid, plan_tiles

    points = ellipsoid(2 * SAMPLE_POINTS, seed=20)
    points += noise * np.random.default_rng(5).normal(size=points.shape)
    np.save(tmp_path / "big.npy", points)
    source = open_source(tmp_path / "big.npy")
    grid = make_grid([source], 10_000)
    tiles = plan_tiles(cell_counts(source, grid), grid, 10_000)
    sampling, halo, _ = choose_sampling(
        (source,), grid, tiles, str(checkpoint), "auto", False, "float32"
    )
    assert sampling == graphfit.patch_sampling(points, model=model) == expected
    assert halo > 0
