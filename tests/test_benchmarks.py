"""Each benchmark's --quick mode runs to the end: its correctness check against the reference
passes and it prints its ratio table (timings are printed, never asserted)."""

import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parent.parent / "benchmarks"


@pytest.mark.parametrize(
    "script",
    [
        "bench_jet_fit.py",
        "bench_extract_patches.py",
        "bench_knn.py",
        "bench_feature_knn.py",
        "bench_edge_mlp.py",
        "bench_inference.py",
        "bench_training.py",
    ],
)
def test_quick_benchmark(script):
    completed = subprocess.run(
        [sys.executable, str(BENCHMARKS / script), "--quick"],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert "check:" in completed.stdout
    assert " x vs " in completed.stdout or "speed-up" in completed.stdout
