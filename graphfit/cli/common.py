"""What the subcommands share: the checkpoint loader, argument types and common options."""

import argparse
import os

from graphfit.inference import PATCH_NEIGHBOR_CHOICES, load_pretrained
from graphfit.network_passes import ALL_SUPPORT_PASSES, DEFAULT_FRAME_FLIPS, FRAME_FLIP_COUNTS
from graphfit.nn import GraphFit

__all__ = [
    "FORMATTER",
    "add_frame_flips",
    "add_patch_neighbors",
    "add_quiet",
    "add_support_passes",
    "count_argument",
    "load_model",
    "patch_neighbors_argument",
    "support_passes_argument",
]

#: Help keeps its line breaks and examples as written.
FORMATTER = argparse.RawDescriptionHelpFormatter


def load_model(checkpoint: str | os.PathLike[str] | None) -> GraphFit:
    """The shipped model (None) or the GraphFit model of a checkpoint file, with the errors of
    :meth:`GraphFit.from_checkpoint` (FileNotFoundError, ValueError: naming the file)."""
    return load_pretrained() if checkpoint is None else GraphFit.from_checkpoint(checkpoint)


def count_argument(text: str) -> int:
    """An int >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or value < 1:
        raise argparse.ArgumentTypeError(f"expected an int >= 1, got {text!r}")
    return value


def patch_neighbors_argument(text: str) -> int | str:
    """--patch-neighbors: "auto", "model" or an int K >= 1 (estimate_normals checks K)."""
    return _name_or_count(text, PATCH_NEIGHBOR_CHOICES, "auto, model or an int K >= 1")


def add_patch_neighbors(command: argparse.ArgumentParser) -> None:
    """Adds --patch-neighbors (estimate_normals' ``patch_neighbors``) to ``command``."""
    command.add_argument(
        "--patch-neighbors",
        type=patch_neighbors_argument,
        default="auto",
        metavar="{auto,model,K}",
        help="the model's patches: auto (sized from each cloud's noise level), model (the "
        "model's own), or K: the model's points per patch drawn from K neighbours "
        "(default: %(default)s)",
    )


def support_passes_argument(text: str) -> int | str:
    """--support-passes: "all" or an int n >= 1."""
    return _name_or_count(text, (ALL_SUPPORT_PASSES,), f"{ALL_SUPPORT_PASSES} or an int >= 1")


def _name_or_count(text: str, names: tuple[str, ...], expected: str) -> int | str:
    """``text`` if it is one of ``names``, else an int >= 1; the error says ``expected``."""
    if text in names:
        return text
    try:
        return count_argument(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None


def add_support_passes(command: argparse.ArgumentParser) -> None:
    """Adds --support-passes (estimate_normals' ``support_passes``) to ``command``."""
    command.add_argument(
        "--support-passes",
        type=support_passes_argument,
        default=ALL_SUPPORT_PASSES,
        metavar="{all,N}",
        help="network passes per patch centre when its P points come from K >= 2P neighbours "
        "(noisy clouds): all (K // P interleaved patches, their normals averaged) or at most N; "
        "1 is the method as published (default: %(default)s)",
    )


def add_quiet(command: argparse.ArgumentParser) -> None:
    """Adds -q/--quiet to ``command``."""
    command.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bars and no summary lines"
    )


def add_frame_flips(command: argparse.ArgumentParser) -> None:
    """Adds --frame-flips (estimate_normals' ``frame_flips``) to ``command``."""
    command.add_argument(
        "--frame-flips",
        type=int,
        choices=FRAME_FLIP_COUNTS,
        default=DEFAULT_FRAME_FLIPS,
        metavar="{" + ",".join(map(str, FRAME_FLIP_COUNTS)) + "}",
        help="in how many sign flips of its PCA frame each patch runs, the normals averaged: 1 "
        "the frame itself, 2 also with its normal axis turned over, 4 all four (normals "
        "independent of turning the cloud), for that many times the network's work "
        "(default: %(default)s)",
    )
