"""Atomic file writes: a temporary file in the target's folder, renamed over the target.

A reader of the target sees either its old contents or the complete new ones, never a partial
file: a writer that fails, a full disk or a Ctrl-C (``KeyboardInterrupt``) leaves the older file
as it was and removes the temporary one.
"""

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_path"]

# Permission bits of a new regular file before the umask (what open() would create).
_NEW_FILE_MODE = 0o666


def _new_file_mode(target: Path) -> int:
    """The permissions of ``target`` if it exists, else those open() would give a new file
    (the umask can only be read by setting it)."""
    if target.exists():
        return stat.S_IMODE(target.stat().st_mode)
    mask = os.umask(0)
    os.umask(mask)
    return _NEW_FILE_MODE & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yields a temporary path beside ``path`` to write; on a clean exit it replaces ``path``.

    The temporary name is hidden (a leading dot) and keeps the target's extension, so writers
    that choose a format from it (numpy, laspy) see the right one. The new file keeps the
    permissions of the file it replaces, or gets those ``open()`` would give it.

    Args:
        path: the file to write; its folder must exist.

    Raises:
        whatever the body raises (``KeyboardInterrupt`` included), after removing the
        temporary file; FileNotFoundError / PermissionError if the folder is missing or
        read-only.
    """
    target = Path(path)
    descriptor, name = tempfile.mkstemp(
        prefix=f".{target.stem}-", suffix=f".partial{target.suffix}", dir=target.parent
    )
    os.close(descriptor)
    temporary = Path(name)
    try:
        os.chmod(temporary, _new_file_mode(target))
        yield temporary
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
