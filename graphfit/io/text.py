"""Text point clouds (.xyz .txt .pts .csv): one point per line, every column kept as written.

Understood at the top of a file: comment lines (``#`` or ``//``), a line naming the columns
(CloudCompare's ``//X Y Z R G B``, a ``#`` line, or a CSV header such as ``x,y,z,intensity``)
and a Leica PTS point-count line. Columns are named by that header, by ``columns=``, or else
``x y z`` followed by ``column4``, ``column5``... (a PTS file of 4 or 7 columns: ``intensity``,
``r g b``). Only columns named as normals (nx/Nx/NormalX/normal_x...) are read as normals.

Writing a cloud read from a text file writes each of its lines as it was (its header lines
included), with the normals (and curvatures) added as the last columns, or written in place of
existing normal columns, as repr-exact floats; the naming line gains ``Nx Ny Nz`` (``//``) or
``nx ny nz``.
"""

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphfit.io.cloud import (
    CURVATURE_NAMES,
    NORMAL_NAMES,
    PointCloud,
    coordinate_indices,
    curvature_name_indices,
    error_reason,
    normal_name_indices,
)

__all__ = ["TEXT_EXTENSIONS", "TextTable", "read_text", "write_text"]

TEXT_EXTENSIONS = (".xyz", ".txt", ".pts", ".csv")
_COMMENT_MARKERS = ("//", "#")
_SEPARATORS = re.compile(r"[\s,;]+")
# Quotes around header names ("x","y","z"), as spreadsheets write them.
_QUOTES = "\"'"
_MIN_COLUMNS = 3
# Leica PTS columns after x y z, by column count.
_PTS_COLUMNS = {4: ("intensity",), 7: ("intensity", "r", "g", "b")}
_CLOUDCOMPARE_NORMALS = ("Nx", "Ny", "Nz")


@dataclass(frozen=True, eq=False)
class TextTable:
    """A text cloud as read: the lines before the data, the data lines, and their columns.

    Attributes:
        header: lines before the first point, as written (no line ends).
        names_line: index in ``header`` of the line that named the columns, or None.
        rows: the data lines, as written.
        delimiter: "," or ";", or None for white space.
        names: one name per column.
        newline: the file's line end.
    """

    header: tuple[str, ...]
    names_line: int | None
    rows: tuple[str, ...]
    delimiter: str | None
    names: tuple[str, ...]
    newline: str


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _tokens(line: str) -> list[str]:
    text = line.strip()
    for marker in _COMMENT_MARKERS:
        if text.startswith(marker):
            text = text[len(marker) :]
            break
    tokens = (token.strip(_QUOTES) for token in _SEPARATORS.split(text.strip()))
    return [token for token in tokens if token]


def _is_header(line: str, seen_header: bool) -> bool:
    """Whether ``line`` comes before the data: blank, a comment, names, or a PTS count."""
    text = line.strip()
    if not text or text.startswith(_COMMENT_MARKERS):
        return True
    tokens = _tokens(text)
    if not any(_is_number(token) for token in tokens):
        return True
    return len(tokens) == 1 and text.isdigit() and not seen_header


def _split(lines: list[str]) -> tuple[list[str], list[str]]:
    count = 0
    while count < len(lines) and _is_header(lines[count], count > 0):
        count += 1
    rows = [
        line
        for line in lines[count:]
        if line.strip() and not line.lstrip().startswith(_COMMENT_MARKERS)
    ]
    return lines[:count], rows


def _delimiter(row: str) -> str | None:
    for candidate in (";", ","):  # ";" first: its fields may hold decimal commas
        if candidate in row:
            return candidate
    return None


def _names_from_header(header: list[str], columns: int) -> int | None:
    """Index of the last header line of ``columns`` non-numeric names, or None."""
    for index in range(len(header) - 1, -1, -1):
        tokens = _tokens(header[index])
        if len(tokens) == columns and not any(_is_number(token) for token in tokens):
            return index
    return None


def read_text(path: Path, columns: Sequence[str] | None = None) -> PointCloud:
    """Reads a text point cloud (see the module docstring).

    Args:
        path: the file.
        columns: one name per column, overriding the file's header; must name x, y, z.

    Raises:
        ValueError: not text, lines that are not numbers or differ in their column count,
            fewer than 3 columns, no points, or column names without x, y, z or of the wrong
            count.
    """
    try:
        with open(path, encoding="utf-8", newline="") as file:  # keep "\r\n" to write it back
            text = file.read()
    except UnicodeDecodeError as error:
        raise ValueError(f"not a text point cloud: {path} ({error_reason(error)})") from None
    header, rows = _split(text.splitlines())
    if not rows:
        raise ValueError(f"no points in {path}: expected at least one line of numbers")
    delimiter = _delimiter(rows[0])
    try:
        table = np.loadtxt(rows, dtype=np.float64, delimiter=delimiter, ndmin=2)
    except ValueError as error:
        raise ValueError(f"could not parse {path} as a text point cloud: {error}") from None
    width = table.shape[1]
    if width < _MIN_COLUMNS:
        raise ValueError(f"expected at least 3 columns (x y z) in {path}, got {width}")
    names_line = _names_from_header(header, width)
    if columns is not None:
        names = list(columns)
        if len(names) != width:
            raise ValueError(
                f"expected one column name per column of {path} ({width}), got {len(names)}: "
                f"{','.join(names)}"
            )
    elif names_line is not None:
        names = _tokens(header[names_line])
    else:
        extra = _PTS_COLUMNS.get(width, ()) if path.suffix.lower() == ".pts" else ()
        names = ["x", "y", "z", *extra]
        names += [f"column{index + 1}" for index in range(len(names), width)]
    coordinates = coordinate_indices(names)
    if coordinates is None:
        raise ValueError(f"expected columns named x, y, z in {path}, got {names}")
    found = normal_name_indices(names)
    normals = None if found is None else table[:, found]
    skipped = {*coordinates, *(found or ())}
    attributes = {name: table[:, i] for i, name in enumerate(names) if i not in skipped}
    source = TextTable(
        tuple(header),
        names_line,
        tuple(rows),
        delimiter,
        tuple(names),
        "\r\n" if "\r\n" in text else "\n",
    )
    return PointCloud(
        table[:, coordinates],
        normals,
        attributes,
        source=source,
        format=path.suffix.lower(),
        path=path,
    )


def _joined(values: np.ndarray, separator: str) -> list[str]:
    """Each row of ``values`` (M, C) as one line of repr-exact numbers (ints as ints)."""
    if values.dtype.kind in "iub":
        return [separator.join(map(str, row)) for row in values.tolist()]
    return [separator.join(map(repr, row)) for row in values.astype(np.float64).tolist()]


def _estimates(
    normals: np.ndarray | None, curvatures: np.ndarray | None
) -> list[tuple[tuple[str, ...], np.ndarray]]:
    pairs = ((NORMAL_NAMES, normals), (CURVATURE_NAMES, curvatures))
    return [(names, values) for names, values in pairs if values is not None]


def _write_lines(path: Path, lines: list[str], newline: str) -> None:
    with open(path, "w", encoding="utf-8", newline="") as file:
        file.writelines(f"{line}{newline}" for line in lines)


_FINDERS = {NORMAL_NAMES: normal_name_indices, CURVATURE_NAMES: curvature_name_indices}


def _named(line: str, names: list[str]) -> str:
    """The naming line ``line`` with ``names`` added in its style (CloudCompare: Nx Ny Nz)."""
    if line.lstrip().startswith("//"):
        names = [
            dict(zip(NORMAL_NAMES, _CLOUDCOMPARE_NORMALS, strict=True)).get(n, n) for n in names
        ]
    separator = "," if "," in line else " "
    return separator.join([line, *names])


def _write_table(
    path: Path, table: TextTable, normals: np.ndarray | None, curvatures: np.ndarray | None
) -> None:
    """The table's lines as read, with the estimates added or written over their columns."""
    separator = table.delimiter or " "
    replaced: dict[int, np.ndarray] = {}  # column index -> its new values
    added_names: list[str] = []
    added: list[np.ndarray] = []
    for names, values in _estimates(normals, curvatures):
        found = _FINDERS[names](table.names)
        if found is None:
            added_names += names
            added.append(values)
        else:
            replaced.update(zip(found, values.T, strict=True))
    header = list(table.header)
    if added_names and table.names_line is not None:
        header[table.names_line] = _named(header[table.names_line], added_names)
    rows = list(table.rows)
    if replaced:  # rare: the file had normal columns; its rows are split and joined again
        texts = {i: _joined(values[:, None], separator) for i, values in replaced.items()}
        for index, row in enumerate(rows):
            tokens = row.split(table.delimiter)
            for i, text in texts.items():
                tokens[i] = text[index]
            rows[index] = separator.join(tokens)
    if added:
        suffixes = _joined(np.concatenate(added, 1), separator)
        rows = [f"{row}{separator}{suffix}" for row, suffix in zip(rows, suffixes, strict=True)]
    _write_lines(path, header + rows, table.newline)


def _write_arrays(
    path: Path, cloud: PointCloud, normals: np.ndarray | None, curvatures: np.ndarray | None
) -> None:
    """A new text file: x y z, the cloud's attributes, then the estimates, under a header
    (CSV: a names line; PTS: the point count; else CloudCompare's ``//x y z ...``)."""
    names = ["x", "y", "z", *cloud.attributes]
    blocks = [cloud.points, *(np.asarray(values)[:, None] for values in cloud.attributes.values())]
    for estimate_names, values in _estimates(normals, curvatures):
        names += estimate_names
        blocks.append(values)
    extension = path.suffix.lower()
    separator = "," if extension == ".csv" else " "
    if extension == ".csv":
        header = [separator.join(names)]
    elif extension == ".pts":
        header = [str(len(cloud))]
    else:
        header = ["//" + " ".join(names)]
    texts = [_joined(block, separator) for block in blocks]
    rows = [separator.join(parts) for parts in zip(*texts, strict=True)]
    _write_lines(path, header + rows, "\n")


def write_text(
    path: Path, cloud: PointCloud, normals: np.ndarray | None, curvatures: np.ndarray | None
) -> None:
    """Writes ``cloud`` with normals (N, 3) and curvatures (N, 2), each optional: the lines of
    its text file as read (see the module docstring), or for a cloud from elsewhere x y z, its
    attributes, nx ny nz and k1 k2 as repr-exact numbers."""
    if isinstance(cloud.source, TextTable):
        _write_table(path, cloud.source, normals, curvatures)
    else:
        _write_arrays(path, cloud, normals, curvatures)
