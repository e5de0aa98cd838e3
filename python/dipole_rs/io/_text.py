"""Text tokenising and writing shared by the PLY and XYZ modules (vectorised with NumPy)."""

from __future__ import annotations

import sys
import warnings

import numpy as np


def tunable(name):
    """A chunk-size constant of the `dipole_rs.io` package, read when used.

    They live on the package (``_CHUNK_BYTES``, ``_CHUNK_ROWS``) so that one setting governs
    every format module, and tests can shrink them there.
    """
    return getattr(sys.modules[__package__], name)


def _line_token_counts(chunk):
    """Whitespace-separated tokens per line of `chunk` (bytes) and the byte where each starts."""
    buf = np.frombuffer(chunk, dtype=np.uint8)
    if buf.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ws = buf <= 32  # ASCII whitespace, as bytes.split() and C isspace() see it
    ws &= (buf == 32) | ((buf >= 9) & (buf <= 13))
    starts = ~ws
    starts[1:] &= ws[:-1]
    token_starts = np.flatnonzero(starts)
    newlines = np.flatnonzero(buf == 10)
    n_lines = len(newlines) + (0 if buf[-1] == 10 else 1)
    bounds = np.empty(n_lines + 1, dtype=np.int64)
    bounds[0] = 0
    bounds[1:len(newlines) + 1] = newlines + 1
    bounds[n_lines] = len(buf)
    counts = np.diff(np.searchsorted(token_starts, bounds))
    return counts, bounds[:n_lines]


def _chunks(data, start=0):
    """Yield (offset, piece) of `data` from `start`, cut just after newlines."""
    pos, n, size = start, len(data), max(int(tunable("_CHUNK_BYTES")), 1)
    while pos < n:
        end = pos + size
        if end < n:
            cut = data.rfind(b"\n", pos, end)
            if cut == -1:
                cut = data.find(b"\n", end)
            end = n if cut == -1 else cut + 1
        else:
            end = n
        yield pos, data[pos:end]
        pos = end


def _parse_floats(text, expected):
    """All whitespace-separated numbers in `text`, or None unless there are exactly `expected`."""
    if expected == 0:
        return np.zeros(0, dtype=np.float64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.fromstring(text, dtype=np.float64, sep=" ")
    except ValueError:
        return None
    return values if values.size == expected else None


def read_lines(path):
    """``(data, starts, ends, n_lines)``: a text file's bytes (CR LF and CR line ends made LF),
    each line's first byte and the byte after its last (the newline excluded), and the number of
    lines (an empty last line not counted)."""
    data = path.read_bytes()
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    buf = np.frombuffer(data, dtype=np.uint8)
    ends = np.flatnonzero(buf == 10)
    starts = np.concatenate([[0], ends + 1])
    ends = np.concatenate([ends, [len(data)]])
    n_lines = len(starts) if ends[-1] > starts[-1] else len(starts) - 1
    return data, starts, ends, n_lines


def numbers(line):
    """The numbers of a line (str or bytes), or None if a token is not one (as NumPy parses
    data lines: no ``1_000``)."""
    if isinstance(line, str):
        line = line.encode("ascii", "replace")
    values = [_token_float(token) for token in line.split()]
    return None if any(v is None for v in values) else values


def parse_lines(data, starts, ends, first, count, widths, path, what="point line", block_lines=1 << 20):
    """``(values (count, width), width)``: the numbers of lines ``first .. first + count - 1`` of
    `data`, each with as many as the first (which must be one of `widths`).

    Raises `PointCloudFormatError` naming the first line with another count or a non-number."""
    from ._common import PointCloudFormatError

    width = len(data[starts[first]:ends[first]].split())
    if width not in widths:
        raise PointCloudFormatError(path, f"a {what} has {' or '.join(map(str, widths))} values, found {width}",
                                    line=first + 1)
    out = np.empty((count, width))
    for block in range(first, first + count, block_lines):
        last = min(block + block_lines, first + count) - 1
        text = data[starts[block]:ends[last]]
        values = _parse_floats(text, (last - block + 1) * width)
        if values is None:
            counts, _ = _line_token_counts(text + b"\n")
            wrong = np.flatnonzero(counts[:last - block + 1] != width)
            if wrong.size:
                raise PointCloudFormatError(path, f"expected {width} values on every {what}, found "
                                                  f"{int(counts[wrong[0]])}", line=block + int(wrong[0]) + 1)
            bad = next(i for i in range(block, last + 1) if numbers(data[starts[i]:ends[i]]) is None)
            raise PointCloudFormatError(path, "a value that is not a number", line=bad + 1)
        out[block - first:last - first + 1] = values.reshape(-1, width)
    return out, width


def is_colour(values):
    """Whether (n, 3) values are 0-255 integers, not all 0 or 1: colour, not a normal."""
    values = np.asarray(values)
    return bool(values.size and np.all(np.isfinite(values)) and np.all(values == np.round(values))
                and values.min() >= 0 and values.max() <= 255 and values.max() > 1)


def colour_column(values, path, line):
    """(n,) uint8 colour from 0-255 integers, or 0-1 floats (scaled), as scan exports write it."""
    from ._common import PointCloudFormatError

    if not np.all(np.isfinite(values)):
        raise PointCloudFormatError(path, "non-finite colour values", line=line)
    if values.size and values.max() <= 1.0 and np.any(values != np.round(values)):
        values = values * 255.0
    values = np.round(values)
    if values.size and (values.min() < 0 or values.max() > 255):
        raise PointCloudFormatError(path, "colour values must lie in 0-255 (or 0-1)", line=line)
    return values.astype(np.uint8)


def _token_float(token):
    """float(token) or None, accepting what `numpy.fromstring` accepts."""
    if b"_" in token:
        return None
    try:
        return float(token)
    except ValueError:
        return None


def _show(token):
    text = token.decode("utf-8", "replace")
    return repr(text if len(text) <= 40 else text[:40] + "...")


def _text_formats(columns):
    formats = []
    for _, c in columns:
        if c.dtype.kind in "iu":
            formats.append("%d")
        elif c.dtype == np.float64:
            formats.append("%.17g")
        else:
            formats.append("%.9g")
    return " ".join(formats)


def _write_text_rows(f, columns, n):
    template = _text_formats(columns)
    chunk_rows = max(int(tunable("_CHUNK_ROWS")), 1)
    for start in range(0, n, chunk_rows):
        stop = min(start + chunk_rows, n)
        block = [c[start:stop].tolist() for _, c in columns]
        text = "".join(template % row + "\n" for row in zip(*block))
        f.write(text.encode("ascii"))
