"""What a training run records besides its weights: the step log and the commit of the source it
ran from."""

import csv
import subprocess
from pathlib import Path

__all__ = ["LOG_COLUMNS", "StepLog", "git_hash"]

#: The columns of ``train_log.csv``: the step, its epoch and learning rate, the loss and its
#: terms (:func:`graphfit.losses.graphfit_loss`), the step's wall-clock seconds.
LOG_COLUMNS = (
    "step",
    "epoch",
    "lr",
    "loss",
    "normal",
    "consistency",
    "input_transform",
    "feature_transform",
    "seconds",
)
_GIT_TIMEOUT_S = 5.0
# graphfit/training/records.py -> the folder holding the graphfit package (a git checkout or not).
_SOURCE_ROOT_DEPTH = 2


def git_hash() -> str | None:
    """The commit of the source tree graphfit runs from, "-dirty" if modified, else None."""
    root = Path(__file__).resolve().parents[_SOURCE_ROOT_DEPTH]

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", *args], cwd=root, capture_output=True, text=True, timeout=_GIT_TIMEOUT_S
        )
        if done.returncode != 0:
            raise subprocess.SubprocessError(done.stderr)
        return done.stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}-dirty" if dirty else commit


class StepLog:
    """``train_log.csv``: one row per step; on resume, rows after the resumed step are dropped
    (they came from a run that went on past its last saved state)."""

    def __init__(self, path: Path, resumed_step: int) -> None:
        rows: list[list[str]] = []
        if resumed_step > 0 and path.is_file():
            with path.open(newline="") as file:
                reader = csv.reader(file)
                next(reader, None)
                rows = [row for row in reader if row and int(row[0]) <= resumed_step]
        self._file = path.open("w", newline="", buffering=1)
        self._writer = csv.writer(self._file)
        self._writer.writerow(LOG_COLUMNS)
        self._writer.writerows(rows)

    def write(
        self, step: int, epoch: int, lr: float, terms: dict[str, float], seconds: float
    ) -> None:
        row = [step, epoch, lr, *(terms[name] for name in LOG_COLUMNS[3:-1]), seconds]
        self._writer.writerow(row)

    def close(self) -> None:
        self._file.close()
