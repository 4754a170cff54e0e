"""The calls that write files: normals of point files, each to an output with all it held."""

import os
import sys
import time
from pathlib import Path

import numpy as np

from graphfit.distributed.estimate import checkpoint_path, input_paths
from graphfit.distributed.outputs import write_output
from graphfit.distributed.runner import (
    DEFAULT_TILE_POINTS,
    CloudJob,
    CloudRun,
    RunSummary,
    check_options,
    connected,
    default_options,
    remove_work,
    wait_for_tiles,
)
from graphfit.distributed.sources import open_source
from graphfit.inference import DEFAULT_BATCH_SIZE
from graphfit.io import LAS_EXTENSIONS

__all__ = ["OUTPUT_FORMATS", "estimate_file_pairs", "estimate_files"]

#: The output formats of :func:`estimate_files`: the input's own, or NPY.
OUTPUT_FORMATS = ("same", "npy")
# The name of the work folder of a file's run, next to its output.
_WORK_PREFIX = ".graphfit-work-"


def estimate_files(
    inputs,
    output_dir: str | os.PathLike[str],
    *,
    client=None,
    tile_points: int = DEFAULT_TILE_POINTS,
    output_format: str = "same",
    model=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int = 1,
    orient: str | None = None,
    viewpoint=None,
    direction=None,
    progress: bool | None = None,
    precision: str = "auto",
    patch_neighbors: int | str = "auto",
    one_cloud: bool = False,
    curvatures: bool = False,
) -> RunSummary:
    """Normals of point files, each its own cloud, written next to everything each file held.

    Every file is computed in tiles as :func:`graphfit.distributed.estimate_normals`
    computes an array (the same normals as one :func:`graphfit.estimate_normals` call on the
    file) and written to ``output_dir`` under its own name (or with ``.npy`` for
    ``output_format="npy"``), in its own format with the normals added and every input
    attribute kept (:mod:`graphfit.distributed.outputs`), atomically. The tiles' results go to
    a work folder next to the output (``.graphfit-work-NAME``), removed once the output is
    written: a rerun after an interruption skips the tiles already done. A file that cannot be
    read does not stop the others: all the others are written, then the error names it.

    Args:
        inputs: paths of LAS/LAZ, NPY, PLY or XYZ/TXT/PTS/CSV files (or one path).
        output_dir: the folder of the outputs (created if missing); no output may be an input.
        output_format: "same" or "npy" (float64 points and normals, then any curvatures).
        one_cloud: take the files as one cloud (the tiles of one survey: neighbourhoods cross
            their borders, as :func:`graphfit.distributed.estimate_cloud` does), each written
            from its part; a file that cannot be read then stops the run. Default: each file
            is its own cloud.
        curvatures: also write the principal curvatures k1 >= k2 (as ``graphfit estimate
            --curvatures`` does; :mod:`graphfit.distributed.outputs`).
        client, tile_points, model, batch_size, num_threads, orient, viewpoint, direction,
            progress, precision, patch_neighbors: as in
            :func:`graphfit.distributed.estimate_normals`.

    Returns:
        :class:`graphfit.distributed.RunSummary` over all files, ``outputs`` the files written.

    Raises:
        TypeError: naming the argument and the value, for an option of the wrong type (a
            ``tile_points`` or ``batch_size`` that is not an int).
        ValueError: naming the argument and the value, for bad options, an output that would
            overwrite an input or two inputs with the same output name; after the other files
            are written, naming each input that could not be read or computed.
    """
    owner = "graphfit.distributed.estimate_files"
    progress = sys.stderr.isatty() if progress is None else bool(progress)
    tile_points, batch_size = check_options(
        owner, tile_points=tile_points, batch_size=batch_size, orient=orient,
        viewpoint=viewpoint, direction=direction, precision=precision,
    )  # fmt: skip
    if output_format not in OUTPUT_FORMATS:
        raise ValueError(
            f"{owner}: expected output_format in {OUTPUT_FORMATS}, got {output_format!r}"
        )
    paths = [path.absolute() for path in input_paths(inputs, owner)]
    folder = Path(output_dir).absolute()
    outputs = [
        folder / (path.name if output_format == "same" else path.stem + ".npy") for path in paths
    ]
    if len(set(outputs)) < len(outputs):
        raise ValueError(f"{owner}: expected inputs with distinct output names, got {paths}")
    folder.mkdir(parents=True, exist_ok=True)
    return _estimate_pairs(
        list(zip(paths, outputs, strict=True)), owner, client=client, tile_points=tile_points,
        model=model, batch_size=batch_size, num_threads=num_threads, orient=orient,
        viewpoint=viewpoint, direction=direction, progress=progress, precision=precision,
        patch_neighbors=patch_neighbors, one_cloud=one_cloud, curvatures=curvatures,
    )  # fmt: skip


def estimate_file_pairs(
    pairs,
    *,
    client=None,
    tile_points: int = DEFAULT_TILE_POINTS,
    model=None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    num_threads: int = 1,
    orient: str | None = None,
    viewpoint=None,
    direction=None,
    progress: bool | None = None,
    precision: str = "auto",
    patch_neighbors: int | str = "auto",
    one_cloud: bool = False,
    curvatures: bool = False,
) -> RunSummary:
    """:func:`estimate_files` with every output named: ``pairs`` of (input, output) paths
    (what ``graphfit estimate`` computes from its arguments). An output in the input's format
    (.las and .laz alike) keeps everything the input held; an ``.npy`` output gets (N, 6)
    points and normals. ``one_cloud`` and the other arguments: as in :func:`estimate_files`.

    Raises:
        ValueError: for an output in another format, and the errors of
            :func:`estimate_files`.
    """
    owner = "graphfit.distributed.estimate_file_pairs"
    progress = sys.stderr.isatty() if progress is None else bool(progress)
    tile_points, batch_size = check_options(
        owner, tile_points=tile_points, batch_size=batch_size, orient=orient,
        viewpoint=viewpoint, direction=direction, precision=precision,
    )  # fmt: skip
    pairs = [(Path(source).absolute(), Path(target).absolute()) for source, target in pairs]
    if not pairs:
        raise ValueError(f"{owner}: expected at least one input file, got none")
    return _estimate_pairs(
        pairs, owner, client=client, tile_points=tile_points, model=model,
        batch_size=batch_size, num_threads=num_threads, orient=orient, viewpoint=viewpoint,
        direction=direction, progress=progress, precision=precision,
        patch_neighbors=patch_neighbors, one_cloud=one_cloud, curvatures=curvatures,
    )  # fmt: skip


def _output_format(source: Path, target: Path, owner: str) -> str:
    """ "same" or "npy" for writing ``target`` from ``source``."""
    same = source.suffix.lower() == target.suffix.lower() or (
        source.suffix.lower() in LAS_EXTENSIONS and target.suffix.lower() in LAS_EXTENSIONS
    )
    if same:
        return "same"
    if target.suffix.lower() == ".npy":
        return "npy"
    raise ValueError(
        f"{owner}: expected the output {target} of {source} in the input's format or .npy, got "
        f"{target.suffix!r}"
    )


def _estimate_pairs(
    pairs, owner: str, *, client, tile_points, model, batch_size, num_threads, orient,
    viewpoint, direction, progress, precision, patch_neighbors, one_cloud, curvatures,
):  # fmt: skip
    """Checks every output, then runs the files each as its own cloud, their tasks together on
    the cluster (a file that fails is reported after the others are written), or all of them
    as one cloud."""
    sources = {source.resolve() for source, _ in pairs}
    formats = []
    for source, target in pairs:
        if target.resolve() in sources:
            raise ValueError(f"{owner}: the output {target} of {source} would overwrite an input")
        formats.append(_output_format(source, target, owner))
    checkpoint = checkpoint_path(model, owner)
    options = default_options(
        batch_size, num_threads, precision, curvatures, orient, viewpoint, direction
    )
    if one_cloud:
        sources = [open_source(path) for path, _ in pairs]
        work = pairs[0][1].parent / f"{_WORK_PREFIX}cloud-{pairs[0][1].name}"
        job = CloudJob(
            tuple(sources), tile_points, checkpoint, patch_neighbors, options, orient, None, work
        )  # fmt: skip
        with connected(client, owner) as own:
            run = CloudRun(own, job)
            for stage in (CloudRun.submit_plan, CloudRun.submit_sampling, CloudRun.submit_tiles):
                stage(run)
            wait_for_tiles(own, [run], progress, owner)
            if run.error is not None:
                raise run.error
            summary = _write_files(run, [output for _, output in pairs], formats)
        if progress:
            print(summary.line())
        return summary
    started = time.perf_counter()
    summary, failures = RunSummary(), []
    with connected(client, owner) as own:
        runs = []  # (run, output, format) of the files still going
        for (path, output), output_format in zip(pairs, formats, strict=True):
            try:
                source = open_source(path)
                work = output.parent / f"{_WORK_PREFIX}{output.name}"
                job = CloudJob(
                    (source,), tile_points, checkpoint, patch_neighbors, options, orient, None,
                    work,
                )  # fmt: skip
                run = CloudRun(own, job)
                run.submit_plan()
                runs.append((run, output, output_format))
            except (OSError, ValueError) as error:
                failures.append(f"{path}: {error}")
        # Every file's stage before any file's next one, so that the files share the cluster.
        for stage in (CloudRun.submit_sampling, CloudRun.submit_tiles):
            going = []
            for run, output, output_format in runs:
                try:
                    stage(run)
                    going.append((run, output, output_format))
                except (OSError, ValueError) as error:
                    failures.append(f"{run.job.sources[0].path}: {error}")
            runs = going
        wait_for_tiles(own, [run for run, _, _ in runs], progress, owner)
        for run, output, output_format in runs:
            try:
                if run.error is not None:
                    raise run.error
                summary.add(_write_files(run, [output], [output_format]))
            except (OSError, ValueError) as error:
                failures.append(f"{run.job.sources[0].path}: {error}")
    summary.seconds = time.perf_counter() - started  # the files ran together: the wall time
    if progress:
        print(summary.line())
    if failures:
        raise ValueError(
            f"{owner}: {len(failures)} of {len(pairs)} inputs failed (the other outputs are "
            f"complete): " + "; ".join(failures)
        )
    return summary


def _write_files(run: CloudRun, outputs: list[Path], formats: list[str]) -> RunSummary:
    """Gathers a finished run's normals in a memory map (a few tiles at a time) and writes
    each of its files' outputs from its slice."""
    results, summary, total = run.finish()
    job = run.job
    folder = job.work_dir / job.key()
    folder.mkdir(parents=True, exist_ok=True)
    normals = _gathered(folder / "normals.npy", (total, 3))
    wanted = job.options["return_curvatures"]
    curvatures = _gathered(folder / "curvatures.npy", (total, 2)) if wanted else None
    for result in results:
        normals[result["indices"]] = result["normals"]
        if wanted:
            curvatures[result["indices"]] = result["curvatures"]
    offset = 0
    for source, output, output_format in zip(job.sources, outputs, formats, strict=True):
        part = slice(offset, offset + source.count)
        write_output(source, output, normals[part], output_format,
                     None if curvatures is None else curvatures[part])  # fmt: skip
        offset += source.count
        summary.outputs.append(output)
    del normals, curvatures
    remove_work(job.work_dir)
    return summary


def _gathered(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A float64 array of ``shape`` for a run's results: memory-mapped at ``path``, in memory
    when empty (a file cannot map zero bytes)."""
    if not shape[0]:
        return np.zeros(shape)
    return np.lib.format.open_memmap(path, mode="w+", dtype=np.float64, shape=shape)
