"""Shared helpers of the benchmarks: the environment header, timing, and the ratio table."""

import argparse
import functools
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.utils.benchmark as benchmark

__all__ = [
    "Row",
    "cpu_description",
    "matmul_gflops",
    "parse_args",
    "pass_cases",
    "print_environment",
    "print_ratios",
    "scan_like_cloud",
    "sweep",
    "thread_counts",
    "time_it",
]

# Minimum measuring time per timed statement (torch.utils.benchmark.Timer.blocked_autorange).
MIN_RUN_TIME_S = 1.0
QUICK_MIN_RUN_TIME_S = 0.2


def scan_like_cloud(count: int, generator: torch.Generator) -> torch.Tensor:
    """Points on a wavy closed surface (a bumpy sphere) with a little noise, like a scan."""
    direction = torch.nn.functional.normalize(torch.randn(count, 3, generator=generator), dim=-1)
    bumps = 1 + 0.1 * torch.sin(5 * direction[:, 0]) * torch.cos(4 * direction[:, 1])
    noise = 1e-3 * torch.randn(count, 1, generator=generator)
    return (direction * (bumps[:, None] + noise)).float()


def parse_args(description: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    return parser.parse_args()


def thread_counts() -> list[int]:
    """1 and all cores (the machine's count, not torch's current setting)."""
    cores = os.cpu_count() or 1
    return sorted({1, cores})


# CPU flags that decide the matrix-product rates (/proc/cpuinfo names).
VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")


def cpu_description() -> str:
    """The CPU model and which of :data:`VECTOR_FLAGS` it has, e.g.
    "Intel(R) Xeon(R) Processor (avx2 avx512f avx512_bf16 amx_bf16)"."""
    cpu, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            lines = cpuinfo.read().splitlines()
        cpu = next(line.split(":", 1)[1].strip() for line in lines if "model name" in line)
        flags = set(next(line for line in lines if line.startswith("flags")).split())
    except (OSError, StopIteration):
        pass
    present = [flag for flag in VECTOR_FLAGS if flag in flags]
    return f"{cpu} ({' '.join(present) or 'no AVX2'})"


# How long each matmul rate is measured for, at least.
MATMUL_SECONDS = 0.2


def matmul_gflops(
    threads: int,
    dtype: torch.dtype,
    rows: int,
    inner: int | None = None,
    columns: int | None = None,
) -> float:
    """This machine's rate of (rows, inner) @ (inner, columns) matrix products in ``dtype`` at
    ``threads`` threads (which it leaves set), in GFLOP/s: the yardstick of the network's rates.
    ``inner`` and ``columns`` default to ``rows`` (square products)."""
    inner = rows if inner is None else inner
    columns = rows if columns is None else columns
    torch.set_num_threads(threads)
    a = torch.randn(rows, inner, dtype=dtype)
    b = torch.randn(inner, columns, dtype=dtype)
    a @ b
    repeats = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < MATMUL_SECONDS or repeats < 3:
        a @ b
        repeats += 1
    return 2 * rows * inner * columns * repeats / elapsed / 1e9


def print_environment(dtype: torch.dtype) -> None:
    print(
        f"torch {torch.__version__} | cores {os.cpu_count()} | torch threads "
        f"{torch.get_num_threads()} | CPU {cpu_description()} | dtype {dtype}"
    )


def time_it(
    fn: Callable[[], object],
    label: str,
    sub_label: str,
    description: str,
    threads: int,
    quick: bool,
) -> benchmark.Measurement:
    """Median wall time of ``fn()`` at ``threads`` threads (torch.utils.benchmark)."""
    timer = benchmark.Timer(
        stmt="fn()",
        globals={"fn": fn},
        label=label,
        sub_label=sub_label,
        description=description,
        num_threads=threads,
    )
    return timer.blocked_autorange(min_run_time=QUICK_MIN_RUN_TIME_S if quick else MIN_RUN_TIME_S)


def pass_cases(implementations: dict[str, Callable], passes: dict[str, Callable], *inputs):
    """Cases for :func:`sweep`: pass name -> implementation name -> a call of
    ``passes[pass_name](implementation, *inputs)``.
    """
    return {
        pass_name: {
            name: functools.partial(run, implementation, *inputs)
            for name, implementation in implementations.items()
        }
        for pass_name, run in passes.items()
    }


def sweep(
    label: str,
    cases: dict[str, dict[str, Callable[[], object]]],
    items: dict[str, int],
    quick: bool,
) -> list["Row"]:
    """Times every implementation of every case at 1 and all threads, prints the
    torch.utils.benchmark comparison table and returns one :class:`Row` per case and thread count.

    Args:
        label: the table's title.
        cases: case name (e.g. "forward") -> implementation name -> a call running it once.
        items: case name -> work items per call, for the rates.
    """
    measurements, rows = [], []
    for case, implementations in cases.items():
        for threads in thread_counts():
            seconds = {}
            for name, fn in implementations.items():
                measurement = time_it(fn, label, f"{case}, {threads} threads", name, threads, quick)
                measurements.append(measurement)
                seconds[name] = measurement.median
            rows.append(Row(f"{case}, {threads} thr", items[case], seconds))
    benchmark.Compare(measurements).print()
    return rows


@dataclass(frozen=True)
class Row:
    """One problem size and thread count: the median seconds of each implementation."""

    name: str
    items: int  # work items per call (patches, queries, ...), for the rate column
    seconds: dict[str, float]


def print_ratios(title: str, rows: Sequence[Row], ours: str, unit: str) -> None:
    """Prints, per row, each implementation's rate and how many times faster ``ours`` is."""
    print(f"\n{title}")
    others = [name for name in rows[0].seconds if name != ours]
    header = f"{'case':<36} {ours + ' ' + unit + '/s':>22}" + "".join(
        f" {name + ' ' + unit + '/s':>24} {'x vs ' + name:>16}" for name in others
    )
    print(header)
    for row in rows:
        line = f"{row.name:<36} {row.items / row.seconds[ours]:>22,.0f}"
        for name in others:
            line += (
                f" {row.items / row.seconds[name]:>24,.0f}"
                f" {row.seconds[name] / row.seconds[ours]:>16.2f}"
            )
        print(line)
