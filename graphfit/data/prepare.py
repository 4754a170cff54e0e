"""Dataset preparation: a folder of meshes into a PCPNet-format dataset with its shape lists.

:func:`prepare_dataset` writes the data and the lists ``train.txt`` and ``validation.txt`` that a
:class:`graphfit.training.TrainConfig` names; :func:`write_split_lists` writes only the lists.

Example:
    >>> info = prepare_dataset("meshes/", "data/pcpnet", ["bull", "hand"])  # doctest: +SKIP
"""

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from graphfit.data.meshes import SETTINGS
from graphfit.data.pcpnet import (
    DEFAULT_EVAL_POINTS,
    DEFAULT_SHAPE_POINTS,
    generate_dataset,
    shape_name,
    write_shape_list,
)
from graphfit.io.mesh import TRIMESH_EXTENSIONS

__all__ = [
    "MESH_EXTENSIONS",
    "TRAINING_SETTINGS",
    "TRAIN_LIST",
    "VALIDATION_LIST",
    "prepare_dataset",
    "write_split_lists",
]

#: The settings of the training shapes: all six benchmark settings. PCPNet trains on clean and
#: noisy shapes only; the density variants (gradient, striped) are where a model trained so lost
#: to the classical estimators, so they are trained on too.
TRAINING_SETTINGS = SETTINGS

#: Mesh file types that :func:`prepare_dataset` picks up from a folder (trimesh reads them all).
MESH_EXTENSIONS = (".ply", *TRIMESH_EXTENSIONS)
#: The shape lists that :func:`write_split_lists` writes, inside the dataset folder.
TRAIN_LIST = "train.txt"
VALIDATION_LIST = "validation.txt"
_MANIFEST = "dataset.json"


def prepare_dataset(
    mesh_dir: str | os.PathLike[str],
    out_root: str | os.PathLike[str],
    validation_meshes: Sequence[str],
    count: int = DEFAULT_SHAPE_POINTS,
    eval_count: int = DEFAULT_EVAL_POINTS,
    seed: int = 0,
) -> dict[str, Any]:
    """Writes a PCPNet-format training dataset from a folder of meshes, with its shape lists.

    Every mesh (files ending in :data:`MESH_EXTENSIONS`) gets its six benchmark settings from
    :func:`graphfit.data.generate_dataset` (which also writes ``<setting>.txt`` and ``all.txt``
    over all meshes). Then:

    - ``train.txt``: the training meshes (all but ``validation_meshes``) in the settings of
      :data:`TRAINING_SETTINGS`, mesh by mesh;
    - ``validation.txt``: the validation meshes in all six settings;
    - ``validation_<setting>.txt``: the validation meshes in one setting each;
    - ``dataset.json``: what this function returns.

    Args:
        mesh_dir: folder of mesh files with distinct stems.
        out_root: output folder, created if needed; nothing is written elsewhere.
        validation_meshes: stems of the meshes held out for validation, at least one, not all.
        count: points sampled per clean shape.
        eval_count: evaluation points (``.pidx``) per shape.
        seed: base seed (each mesh's data depends only on it and the mesh's stem).

    Returns:
        ``{"out_root", "train_list", "validation_list", "validation_setting_lists"
        (setting -> file name), "train_meshes", "validation_meshes", "train_shapes",
        "validation_shapes", "count", "eval_count", "seed"}``: list files as names inside
        ``out_root``, ready for :class:`graphfit.training.TrainConfig`.

    Raises:
        FileNotFoundError: ``mesh_dir`` is not a folder.
        TypeError: ``validation_meshes`` is a single string.
        ValueError: no meshes, an unknown or repeated validation mesh, no training mesh left;
            :func:`graphfit.data.generate_dataset`'s errors.
    """
    mesh_dir, out_root = Path(mesh_dir), Path(out_root)
    if not mesh_dir.is_dir():
        raise FileNotFoundError(f"prepare_dataset: mesh folder not found: {mesh_dir}")
    if isinstance(validation_meshes, str):
        raise TypeError(
            "prepare_dataset: expected validation_meshes to be a list of mesh stems, "
            f"got the string {validation_meshes!r}"
        )
    meshes = sorted(
        path
        for path in mesh_dir.iterdir()
        if path.is_file() and path.suffix.lower() in MESH_EXTENSIONS
    )
    if not meshes:
        raise ValueError(f"prepare_dataset: no mesh files {MESH_EXTENSIONS} in {mesh_dir}")
    by_stem = {path.stem: path for path in meshes}
    validation = list(validation_meshes)
    unknown = [stem for stem in validation if stem not in by_stem]
    if unknown:
        raise ValueError(
            f"prepare_dataset: validation meshes {unknown} are not in {mesh_dir}; "
            f"available: {sorted(by_stem)}"
        )
    if len(set(validation)) != len(validation):
        raise ValueError(f"prepare_dataset: validation_meshes lists a mesh twice: {validation}")
    training = [path for path in meshes if path.stem not in set(validation)]
    if not validation or not training:
        raise ValueError(
            "prepare_dataset: expected at least one validation and one training mesh, got "
            f"{len(validation)} validation meshes of {len(meshes)}"
        )

    generate_dataset(
        [*training, *(by_stem[stem] for stem in validation)], out_root, count, eval_count, seed
    )
    info = {
        "out_root": str(out_root),
        **write_split_lists(out_root, [path.stem for path in training], validation),
        "count": count,
        "eval_count": eval_count,
        "seed": seed,
    }
    (out_root / _MANIFEST).write_text(json.dumps(info, indent=2))
    return info


def write_split_lists(
    root: str | os.PathLike[str], train_meshes: Sequence[str], validation_meshes: Sequence[str]
) -> dict[str, Any]:
    """Writes the shape lists of a train/validation split of meshes into a dataset folder.

    :func:`prepare_dataset` calls this after generating the data; call it alone to split a
    folder that :func:`graphfit.data.generate_dataset` already wrote (the shapes are not
    checked). Writes ``train.txt`` (training meshes x :data:`TRAINING_SETTINGS`),
    ``validation.txt`` (validation meshes x all six settings) and ``validation_<setting>.txt``.

    Args:
        root: the dataset folder.
        train_meshes: mesh stems for training, at least one.
        validation_meshes: mesh stems for validation, at least one, none of them for training.

    Returns:
        ``{"train_list", "validation_list", "validation_setting_lists", "train_meshes",
        "validation_meshes", "train_shapes", "validation_shapes"}`` (list file names inside
        ``root``, shape names).

    Raises:
        ValueError: an empty split, a mesh in both, or an invalid name.
    """
    root = Path(root)
    train_meshes, validation_meshes = list(train_meshes), list(validation_meshes)
    overlap = sorted(set(train_meshes) & set(validation_meshes))
    if overlap or not train_meshes or not validation_meshes:
        raise ValueError(
            "write_split_lists: expected non-empty, disjoint training and validation meshes, "
            f"got {len(train_meshes)} training, {len(validation_meshes)} validation, "
            f"both: {overlap}"
        )
    train_shapes = [shape_name(stem, s) for stem in train_meshes for s in TRAINING_SETTINGS]
    validation_shapes = [shape_name(stem, s) for stem in validation_meshes for s in SETTINGS]
    setting_lists = {setting: f"validation_{setting}.txt" for setting in SETTINGS}
    write_shape_list(root / TRAIN_LIST, train_shapes)
    write_shape_list(root / VALIDATION_LIST, validation_shapes)
    for setting, name in setting_lists.items():
        write_shape_list(root / name, [shape_name(stem, setting) for stem in validation_meshes])
    return {
        "train_list": TRAIN_LIST,
        "validation_list": VALIDATION_LIST,
        "validation_setting_lists": setting_lists,
        "train_meshes": train_meshes,
        "validation_meshes": validation_meshes,
        "train_shapes": train_shapes,
        "validation_shapes": validation_shapes,
    }
