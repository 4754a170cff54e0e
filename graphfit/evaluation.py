"""The PCPNet benchmark protocol: a learned model and the classical baselines on a list of shapes.

For every shape of a list, on its evaluation points (``<name>.pidx``, every point if absent),
normals are estimated by the model (if given) and by each classical method of
:mod:`graphfit.baselines` at each k, and scored against the ground truth (``<name>.normals``):

- per shape: RMSE of the unoriented angle (degrees), PGP5 and PGP10 (shares of points with an
  error below 5 and 10 degrees), see :mod:`graphfit.metrics`;
- per setting (``clean``, ``noise_low``, ... the suffix of the shape name, see
  :func:`setting_of_shape`): the mean of the per-shape values over the shapes of that setting;
- headline (``average``): the mean of the per-setting values over the settings present.

For the classical methods the report also selects, in each setting, the k of least RMSE of each
method ("PCA at its best k") and the best (method, k) overall: the "best classical" row, the bar a
learned model has to beat. Note that this is an oracle choice made on the test data itself, per
setting, so it favours the baselines. The model's relative improvement over it is
``1 - rmse_model / rmse_best_classical`` (0.3 = 30% lower RMSE), per setting and for the averages.

Example:
    >>> report = evaluate("pcpnet", "pcpnet/all.txt", model=model)  # doctest: +SKIP
    >>> print(report.format_table())  # doctest: +SKIP
    >>> report.to_json("eval.json")  # doctest: +SKIP
"""

import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from graphfit.baselines import (
    CLASSICAL_KS,
    CLASSICAL_METHODS,
    build_tree,
    classical_normals,
    min_neighbors,
)
from graphfit.data.meshes import SETTINGS
from graphfit.data.patches import interleaved_patches, to_world_frame
from graphfit.data.pcpnet import PointCloudShape, check_shape_names, read_shape, read_shape_list
from graphfit.evaluation_report import (
    AVERAGE,
    MODEL_KEY,
    PATCH_JET_KEY,
    BestChoice,
    EvaluationReport,
    Scores,
    ShapeResult,
    classical_key,
)
from graphfit.inference import estimate_normals, patch_sampling, required_points
from graphfit.inputs import normalise_cloud
from graphfit.network_passes import (
    ALL_SUPPORT_PASSES,
    DEFAULT_FRAME_FLIPS,
    check_frame_flips,
    check_support_passes,
    passes_per_centre,
)
from graphfit.nn import GraphFit
from graphfit.ops import KDTree, jet_fit
from graphfit.validation import as_int, check_at_least, check_sweep

__all__ = [
    "AVERAGE",
    "BestChoice",
    "CLASSICAL_KS",
    "CLASSICAL_METHODS",
    "DEFAULT_BATCH_SIZE",
    "MODEL_KEY",
    "PATCH_JET_KEY",
    "PCPNET_SUFFIXES",
    "EvaluationReport",
    "Scores",
    "ShapeResult",
    "classical_key",
    "evaluate",
    "setting_of_shape",
]

#: Patches per model forward pass. The paper's model holds (B, 128, 500, 40) float32 edge
#: features in its second graph block, 1.3 GB at B = 64.
DEFAULT_BATCH_SIZE = 64

# Missing shapes named in a FileNotFoundError before the list is cut short.
_NAMES_SHOWN = 5


#: The PCPNet dataset's own shape-name suffixes (its test lists, e.g. ``testset_all.txt``) and
#: the settings they are: white noise of 1%, 5% and 10% of the shape's bounding-box radius (the
#: 0.125%, 0.6% and 1.2% of the diagonal of the paper), the density gradient and the stripes.
PCPNET_SUFFIXES: dict[str, str] = {
    "_noise_white_1.00e-02": "noise_low",
    "_noise_white_5.00e-02": "noise_med",
    "_noise_white_1.00e-01": "noise_high",
    "_ddist_minmax_layers": "striped",
    "_ddist_minmax": "gradient",
}
# A clean PCPNet shape is named by its mesh and point count alone, e.g. "fandisk100k".
_PCPNET_CLEAN_NAME = re.compile(r".*[A-Za-z_].*\d+k")


def setting_of_shape(name: str) -> str:
    """The benchmark setting of a shape: ``<stem>_<setting>`` (see
    :func:`graphfit.data.pcpnet.shape_name`), e.g. ``"noise_med"`` for ``"bunny_noise_med"``,
    or a name of the PCPNet dataset itself: ``"fandisk100k"`` is clean,
    ``"fandisk100k_noise_white_1.00e-02"`` noise_low (see :data:`PCPNET_SUFFIXES`).

    Raises:
        ValueError: a name that is neither (pass ``setting_of=`` to :func:`evaluate` for other
            naming schemes).
    """
    suffixes = {f"_{setting}": setting for setting in SETTINGS} | PCPNET_SUFFIXES
    for suffix in sorted(suffixes, key=len, reverse=True):  # longest suffix first
        if name.endswith(suffix) and len(name) > len(suffix):
            return suffixes[suffix]
    if _PCPNET_CLEAN_NAME.fullmatch(name):
        return "clean"
    raise ValueError(
        f"cannot tell the setting of shape {name!r}: expected a name ending in _<setting> with "
        f"a setting in {SETTINGS}, a PCPNet name (<mesh><count>k, optionally followed by one of "
        f"{tuple(PCPNET_SUFFIXES)}), or pass setting_of= for other names"
    )


# ----------------------------------------------------------------------- evaluation


def _shape_names(shape_list: str | os.PathLike[str] | Sequence[str]) -> list[str]:
    if isinstance(shape_list, str | os.PathLike):
        return read_shape_list(shape_list)
    return check_shape_names("evaluate", "shape_list", shape_list)


def _check_files(root: Path, names: Sequence[str]) -> None:
    """Fail before any work if a listed shape or its ground truth is missing."""
    for suffix, what in ((".xyz", "points"), (".normals", "ground-truth normals")):
        missing = [name for name in names if not (root / f"{name}{suffix}").is_file()]
        if missing:
            shown = ", ".join(missing[:_NAMES_SHOWN])
            shown += ", ..." if len(missing) > _NAMES_SHOWN else ""
            raise FileNotFoundError(
                f"{len(missing)} listed shape(s) have no {suffix} file ({what}) in {root}: {shown}"
            )


def _check_shape_size(shape: PointCloudShape, needed: int, what: str) -> None:
    if len(shape.points) < needed:
        raise ValueError(
            f"shape {shape.name!r} has {len(shape.points)} points, fewer than the {needed} "
            f"neighbours of {what}"
        )


def _patch_jet_normals(
    points: np.ndarray,
    indices: np.ndarray,
    model: GraphFit,
    patch_neighbors: int | str,
    support_passes: int | str,
) -> np.ndarray:
    """(Q, 3) normals of the unweighted jet of the model's order on the points the model weights
    at ``indices`` (the same sampling, cloud normalisation and PCA frames; every pass's patch,
    the centre once), in world axes."""
    sampling = patch_sampling(points, model=model, patch_neighbors=patch_neighbors)
    passes = passes_per_centre(sampling, support_passes)
    normalised, _ = normalise_cloud(np.asarray(points, dtype=np.float64))
    tree = KDTree(torch.from_numpy(normalised).float())
    every_pass = interleaved_patches(tree, torch.from_numpy(indices), *sampling, passes)
    support = torch.cat(
        [every_pass[0].points, *(patches.points[:, 1:] for patches in every_pass[1:])], dim=1
    )
    weights = support.new_ones(support.shape[:2])
    local = jet_fit(support, weights, model.config.jet_order).normal  # patch frame
    return to_world_frame(local, every_pass[0].rotation).numpy()


def _evaluate_shape(
    shape: PointCloudShape,
    setting: str,
    model: GraphFit | None,
    ks: tuple[int, ...],
    methods: tuple[str, ...],
    batch_size: int,
    max_eval_points: int | None,
    patch_neighbors: int | str,
    support_passes: int | str,
    frame_flips: int,
) -> ShapeResult:
    if shape.eval_indices is None:
        indices = np.arange(len(shape.points), dtype=np.int64)
    else:
        indices = shape.eval_indices
    if max_eval_points is not None:
        indices = indices[:max_eval_points]
    gt = shape.normals[indices]
    scores: dict[str, Scores] = {}
    seconds: dict[str, float] = {}
    if model is not None:  # estimate_normals builds its own (float32, centred) tree
        start = time.perf_counter()
        normals = estimate_normals(
            shape.points,
            indices,
            model,
            batch_size=batch_size,
            progress=False,
            patch_neighbors=patch_neighbors,
            support_passes=support_passes,
            frame_flips=frame_flips,
        )
        seconds[MODEL_KEY] = time.perf_counter() - start
        scores[MODEL_KEY] = Scores.of(normals, gt)
        patch_jet = _patch_jet_normals(
            shape.points, indices, model, patch_neighbors, support_passes
        )
        scores[PATCH_JET_KEY] = Scores.of(patch_jet, gt)
    if methods:
        start = time.perf_counter()
        sweep = classical_normals(shape.points, indices, ks, methods, tree=build_tree(shape.points))
        seconds["classical"] = time.perf_counter() - start
        for (method, k), normals in sweep.items():
            scores[classical_key(method, k)] = Scores.of(normals, gt)
    return ShapeResult(shape.name, setting, len(indices), scores, seconds)


def evaluate(
    data_root: str | os.PathLike[str],
    shape_list: str | os.PathLike[str] | Sequence[str],
    *,
    model: GraphFit | None = None,
    classical: bool = True,
    ks: Sequence[int] = CLASSICAL_KS,
    methods: Sequence[str] = CLASSICAL_METHODS,
    batch_size: int = DEFAULT_BATCH_SIZE,
    setting_of: Callable[[str], str] = setting_of_shape,
    max_eval_points: int | None = None,
    progress: bool = True,
    patch_neighbors: int | str = "auto",
    support_passes: int | str = ALL_SUPPORT_PASSES,
    frame_flips: int = DEFAULT_FRAME_FLIPS,
) -> EvaluationReport:
    """Runs the PCPNet benchmark protocol on a list of shapes (see the module docstring).

    Args:
        data_root: folder of the PCPNet-format shapes (see :mod:`graphfit.data.pcpnet`); each
            needs ``<name>.xyz`` and ``<name>.normals``; ``<name>.pidx`` selects the evaluation
            points (every point if absent).
        shape_list: a list file (one name per line), or the names themselves.
        model: a :class:`graphfit.nn.GraphFit` to evaluate (left in the train/eval mode it
            had), or None for the classical baselines only.
        classical: run the classical baselines. Default True.
        ks: neighbourhood sizes of the classical baselines. Default :data:`CLASSICAL_KS`.
        methods: classical methods, from :data:`CLASSICAL_METHODS` (default all three).
        batch_size: patches per model forward pass. Default :data:`DEFAULT_BATCH_SIZE`.
        setting_of: maps a shape name to its setting. Default :func:`setting_of_shape`
            (``<stem>_<setting>``, the names that
            :func:`graphfit.data.pcpnet.generate_dataset` writes).
        max_eval_points: evaluate only the first this many evaluation points of each shape (a
            fixed subset, for quicker runs); default None, all of them as the protocol says.
        progress: show a progress bar over shapes (tqdm, on stderr). Default True.
        patch_neighbors: the model's patch support, as in
            :func:`graphfit.inference.estimate_normals` (default "auto": chosen per shape from
            its noise level).
        support_passes: the model's passes per patch centre, as in
            :func:`graphfit.inference.estimate_normals` (default "all"). The unweighted jet of
            the report's patch-jet row is fitted to the same points (every pass's).
        frame_flips: the sign flips of its frame each patch runs in, as in
            :func:`graphfit.inference.estimate_normals` (default 1).

    Returns:
        :class:`EvaluationReport`.

    Raises:
        FileNotFoundError: the list file, or a listed shape's ``.xyz`` or ``.normals``, is
            missing (checked for every shape before any work).
        TypeError: ``model`` is not a GraphFit; bad ks / methods types; a ``batch_size`` or
            ``max_eval_points`` that is not an int.
        ValueError: nothing to evaluate (no model and ``classical=False``), bad ks or methods
            (see :func:`graphfit.baselines.classical_normals`), a batch size or
            ``max_eval_points`` below 1, an empty or repeating shape list, a shape name
            without a known setting, a shape with fewer points than the largest k (or the
            model's patches: see :func:`graphfit.inference.required_points`), a bad
            ``patch_neighbors``, ``support_passes`` or ``frame_flips``, any of them given
            other than its default without a model, or the
            file errors of
            :func:`graphfit.data.pcpnet.read_shape`.
    """
    if model is not None and not isinstance(model, GraphFit):
        raise TypeError(f"expected model to be a graphfit GraphFit, got {type(model).__name__}")
    if model is None and not classical:
        raise ValueError("nothing to evaluate: pass a model or classical=True")
    if classical:
        ks, methods = check_sweep(ks, methods, min_neighbors)
    else:
        ks, methods = (), ()
    batch_size = as_int(batch_size, "batch_size", "evaluate")
    check_at_least("evaluate", "batch_size", batch_size, 1)
    if model is None and patch_neighbors != "auto":
        raise ValueError(
            f"patch_neighbors={patch_neighbors!r} has no effect without a model: pass a model "
            "or leave it at 'auto'"
        )
    if model is None and support_passes != ALL_SUPPORT_PASSES:
        raise ValueError(
            f"support_passes={support_passes!r} has no effect without a model: pass a model "
            f"or leave it at {ALL_SUPPORT_PASSES!r}"
        )
    if model is None and frame_flips != DEFAULT_FRAME_FLIPS:
        raise ValueError(
            f"frame_flips={frame_flips!r} has no effect without a model: pass a model or "
            f"leave it at {DEFAULT_FRAME_FLIPS}"
        )
    support_passes = check_support_passes(support_passes, owner="evaluate")
    frame_flips = check_frame_flips(frame_flips, owner="evaluate")
    needed = None if model is None else required_points(model, patch_neighbors, owner="evaluate")
    if max_eval_points is not None:
        max_eval_points = as_int(max_eval_points, "max_eval_points", "evaluate")
        check_at_least("evaluate", "max_eval_points", max_eval_points, 1)
    root = Path(data_root)
    names = _shape_names(shape_list)
    settings = {name: setting_of(name) for name in names}
    for name, setting in settings.items():
        if not isinstance(setting, str) or setting == AVERAGE:
            raise ValueError(
                f"setting_of({name!r}) gave {setting!r}: expected a str other than {AVERAGE!r}"
            )
    _check_files(root, names)

    results = []
    for name in tqdm(names, desc="evaluate", unit="shape", disable=not progress, file=sys.stderr):
        shape = read_shape(root, name)
        if ks:
            _check_shape_size(shape, ks[-1], f"k={ks[-1]}")
        if needed is not None:
            _check_shape_size(shape, needed, "the model's patches")
        results.append(
            _evaluate_shape(
                shape,
                settings[name],
                model,
                ks,
                methods,
                batch_size,
                max_eval_points,
                patch_neighbors,
                support_passes,
                frame_flips,
            )
        )
    has_model = model is not None
    return EvaluationReport(tuple(results), ks, methods, has_model, has_patch_jet=has_model)
