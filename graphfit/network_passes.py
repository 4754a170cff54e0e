"""The network passes of :func:`graphfit.estimate_normals`: which requested points each pass
serves (``points_per_pass``), how many interleaved patches each centre gets
(``support_passes``), in how many sign flips of its frame each patch runs (``frame_flips``),
and the normals and curvatures of the fitted jets at the points served."""

import itertools

import numpy as np
import torch
from torch import Tensor

from graphfit.data.patches import (
    PatchSampling,
    interleaved_patches,
    to_patch_frame,
    to_world_frame,
)
from graphfit.nn import GraphFit
from graphfit.ops import KDTree, jet_curvatures, jet_normals_at
from graphfit.validation import as_int, check_at_least

__all__ = [
    "ALL_SUPPORT_PASSES",
    "COVER_SEED",
    "DEFAULT_FRAME_FLIPS",
    "FRAME_FLIPS",
    "FRAME_FLIP_COUNTS",
    "add_aligned",
    "check_frame_flips",
    "check_support_passes",
    "cover_queries",
    "jet_estimates",
    "passes_per_centre",
]

# The named choice of support_passes: every interleaved subsampling, K // P.
ALL_SUPPORT_PASSES = "all"
# The proper sign flips of a patch's PCA frame (x, y, z axes scaled by these; determinant +1):
# the frames in which the patch frame's sign convention presents the same patch when the cloud
# is turned, all of which training saw. The first is the frame itself, the second turns the
# normal axis over.
FRAME_FLIPS = ((1.0, 1.0, 1.0), (1.0, -1.0, -1.0), (-1.0, -1.0, 1.0), (-1.0, 1.0, -1.0))
# How many of them a patch may run in: the frame alone (the method as published, the default),
# with its normal axis turned over, or all four (a group: the result no longer depends on the
# sign convention). Three would be no group, and was never measured.
FRAME_FLIP_COUNTS = (1, 2, 4)
DEFAULT_FRAME_FLIPS = 1
# Seed of the fixed random order in which the centres of shared passes are chosen (results are
# reproducible).
COVER_SEED = 0


def check_support_passes(support_passes: int | str, owner: str) -> int | str:
    """``support_passes`` of :func:`graphfit.estimate_normals`, checked: "all" or an int >= 1.

    Raises:
        TypeError, ValueError: naming ``owner``, the argument and the value.
    """
    if isinstance(support_passes, str):
        if support_passes != ALL_SUPPORT_PASSES:
            raise ValueError(
                f"{owner}: expected support_passes as {ALL_SUPPORT_PASSES!r} or an int >= 1, "
                f"got {support_passes!r}"
            )
        return support_passes
    passes = as_int(support_passes, "support_passes", owner)
    check_at_least(owner, "support_passes", passes, 1)
    return passes


def check_frame_flips(frame_flips: int, owner: str) -> int:
    """``frame_flips`` of :func:`graphfit.estimate_normals`, checked: one of
    :data:`FRAME_FLIP_COUNTS`.

    Raises:
        TypeError, ValueError: naming ``owner``, the argument and the value.
    """
    flips = as_int(frame_flips, "frame_flips", owner)
    if flips not in FRAME_FLIP_COUNTS:
        raise ValueError(
            f"{owner}: expected frame_flips in {FRAME_FLIP_COUNTS}, got {frame_flips!r}"
        )
    return flips


def passes_per_centre(sampling: PatchSampling, support_passes: int | str) -> int:
    """The network passes each centre gets with the patches ``sampling`` and a checked
    ``support_passes``: K // P for "all", else at most that."""
    most = sampling.patch_neighbors // sampling.points_per_patch
    return most if support_passes == ALL_SUPPORT_PASSES else min(support_passes, most)


def cover_queries(tree: KDTree, cloud_size: int, queries: Tensor, points_per_pass: int) -> Tensor:
    """Which requested points each network pass serves: (C, points_per_pass) int64 positions
    into ``queries``, a row per pass, its centre first, -1 where a row has fewer points.

    Greedy, in a fixed random order of the queries: an unserved query becomes a centre and
    serves the unserved queries among its ``points_per_pass`` nearest neighbours (itself
    included). With 1, every query is its own centre.
    """
    count = queries.shape[0]
    if points_per_pass == 1:
        return torch.arange(count)[:, None]
    position = np.full(cloud_size, -1)
    position[queries.numpy()] = np.arange(count)
    # (M, points_per_pass) query positions, -1 for points that were not requested
    nearest = position[tree.knn(queries, points_per_pass).idx.numpy()]
    served = np.zeros(count, dtype=bool)
    rows = np.full((count, points_per_pass), -1)
    passes = 0
    for query in np.random.default_rng(COVER_SEED).permutation(count):
        if served[query]:
            continue
        members = nearest[query]
        members = members[members >= 0]
        members = members[~served[members]]  # the query itself is its own nearest neighbour
        served[members] = True
        rows[passes, : len(members)] = members
        passes += 1
    return torch.from_numpy(rows[:passes])


def add_aligned(
    normal_sum: Tensor, curvature_sum: Tensor | None, normals: Tensor, curvatures: Tensor | None
) -> tuple[Tensor, Tensor | None]:
    """``normals`` (..., 3) added to ``normal_sum`` with the sign that agrees with it (so that
    unit normals never cancel), and their curvatures (..., 2) to ``curvature_sum`` (None: none)
    as they are for that sign: a flipped normal negates its curvatures and swaps them, so that
    k1 >= k2 stays true."""
    flipped = (normals * normal_sum).sum(-1, keepdim=True) < 0  # (..., 1)
    normal_sum = normal_sum + torch.where(flipped, -normals, normals)
    if curvature_sum is not None:
        curvature_sum = curvature_sum + torch.where(flipped, -curvatures.flip(-1), curvatures)
    return normal_sum, curvature_sum


def jet_estimates(
    network: GraphFit,
    sampling: PatchSampling,
    passes: int,
    tree: KDTree,
    normalised: Tensor,
    queries: Tensor,
    served: Tensor,
    precision: str,
    return_curvatures: bool,
    frame_flips: int,
) -> tuple[Tensor, Tensor | None]:
    """Normals (C, m, 3) (float64, world frame) and, if asked, curvatures (C, m, 2) (in
    1 / the units of ``normalised``) of the
    points ``served`` (C, m) (positions into ``queries``, the centre first, -1 for none) from
    ``passes`` network passes over the C centres' interleaved patches (drawn as ``sampling``
    says): each point gets each pass's jet at its own position (the centre at the origin),
    the passes' normals summed with signs aligned to the sum so far (so they never cancel) and
    normalised, their curvatures averaged with them (a flipped normal flips its curvatures'
    signs and order). With ``frame_flips`` f > 1 each patch also runs in the next f - 1 of
    :data:`FRAME_FLIPS`, its points' axes flipped, and those normals are turned back and join
    the sum (curvatures, relative to the normal, are unchanged by a rotation). ``precision``
    applies to the network alone."""
    members = queries[served.clamp(min=0)]  # (C, m) cloud indices; empty slots: the centre's
    members = torch.where(served >= 0, members, members[:, :1])
    every_pass = interleaved_patches(tree, members[:, 0], *sampling, passes)
    rotation = every_pass[0].rotation.double()
    scale = every_pass[0].scale.double()[:, None, None]
    offsets = normalised[members] - normalised[members[:, :1]]  # (C, m, 3)
    local = to_patch_frame(offsets, rotation) / scale  # the patch frame
    device = next(network.parameters()).device
    normal_sum = curvature_sum = None
    flips = torch.tensor(FRAME_FLIPS[:frame_flips], dtype=torch.float64)  # each its own inverse
    for patches, flip in itertools.product(every_pass, flips):
        with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bfloat16"):
            output = network((patches.points * flip.float()).to(device))
        jet_frame = output.input_transform
        jet_frame = torch.eye(3).expand(len(members), 3, 3) if jet_frame is None else jet_frame
        jet_frame = jet_frame.cpu().double()
        beta = output.beta.cpu().double()
        xy = ((local * flip) @ jet_frame)[..., :2]
        # jet -> flipped patch frame -> patch frame
        normals = (jet_normals_at(beta, xy) @ jet_frame.transpose(1, 2)) * flip
        curvatures = jet_curvatures(beta, xy) if return_curvatures else None
        if normal_sum is None:
            normal_sum, curvature_sum = normals, curvatures
        else:
            normal_sum, curvature_sum = add_aligned(normal_sum, curvature_sum, normals, curvatures)
    world = torch.nn.functional.normalize(to_world_frame(normal_sum, rotation), dim=-1)
    if not return_curvatures:
        return world, None
    # patch units: normalised units / scale
    return world, curvature_sum / (len(every_pass) * frame_flips * scale)
