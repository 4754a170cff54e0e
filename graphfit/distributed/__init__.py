"""Tiled, out-of-core normal estimation on Dask: scans bigger than memory or than one machine.

    >>> import graphfit.distributed
    >>> normals = graphfit.distributed.estimate_normals(points, tile_points=200_000)
    >>> graphfit.distributed.estimate_files(["a.laz", "b.laz"], "out/", client="tcp://host:8786")

The same normals as one :func:`graphfit.estimate_normals` call, from spatial tiles with halos
(:mod:`graphfit.distributed.tiles`) computed by Dask workers that read their own points. Needs
the ``distributed`` extra (``pip install "graphfit[distributed]"``); ``import graphfit`` does
not import this package or Dask.
"""

from graphfit.distributed.estimate import estimate_cloud, estimate_normals
from graphfit.distributed.files import OUTPUT_FORMATS, estimate_file_pairs, estimate_files
from graphfit.distributed.runner import DEFAULT_TILE_POINTS, RunSummary

__all__ = [
    "DEFAULT_TILE_POINTS",
    "OUTPUT_FORMATS",
    "RunSummary",
    "estimate_cloud",
    "estimate_file_pairs",
    "estimate_files",
    "estimate_normals",
]
