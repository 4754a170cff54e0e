"""The arithmetic of the network's matrix products, chosen from the CPU.

bfloat16 pays only where the CPU multiplies it natively: AMX tiles (``amx_bf16``) or AVX-512
BF16 (``avx512_bf16``), where torch's bfloat16 products run several times faster than float32.
Elsewhere (AVX2) oneDNN emulates them at a few percent of the float32 rate. ``"auto"`` picks
bfloat16 exactly where it is native. Whatever the choice, only the network's products run in
reduced precision: the patches, the jet fit and the normals stay in float32/float64, and
training keeps float32 master weights (autocast casts copies).
"""

import contextlib
import functools
from pathlib import Path

import torch

__all__ = ["PRECISIONS", "autocast_for", "native_bfloat16", "resolve_precision"]

#: The values a ``precision`` argument takes.
PRECISIONS = ("auto", "float32", "bfloat16")
# /proc/cpuinfo flags of native bfloat16 arithmetic (Intel AMX, AVX-512 BF16; AMD Zen 4+ has the
# latter).
_BFLOAT16_FLAGS = ("amx_bf16", "avx512_bf16")
_CPUINFO = Path("/proc/cpuinfo")


@functools.cache
def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AMX or AVX-512 BF16), read once from the
    CPU flags; False where they cannot be read (non-Linux systems)."""
    try:
        text = _CPUINFO.read_text()
    except OSError:
        return False
    flags = next((line for line in text.splitlines() if line.startswith("flags")), "").split()
    return any(flag in flags for flag in _BFLOAT16_FLAGS)


def resolve_precision(owner: str, precision: object, device: torch.device | str = "cpu") -> str:
    """``precision`` as "float32" or "bfloat16": "auto" becomes bfloat16 where ``device``
    multiplies it natively (a CPU with :func:`native_bfloat16`, a CUDA GPU that supports it),
    float32 elsewhere.

    Raises:
        ValueError: for anything but one of :data:`PRECISIONS`, naming ``owner``.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"{owner}: expected precision in {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    kind = torch.device(device).type
    if kind == "cuda":
        native = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    else:
        native = kind == "cpu" and native_bfloat16()
    return "bfloat16" if native else "float32"


def autocast_for(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The autocast context of a resolved ``precision`` on ``device``: bfloat16 autocast for
    "bfloat16" (where the device has autocast), nothing for "float32"."""
    if precision == "bfloat16" and torch.amp.is_autocast_available(device.type):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
