"""Events as text: CSV or whitespace-separated ``t x y p`` (v2e's ``--dvs_text``, tonic/Metavision CSV dumps).

Rules (docs/sources.md): lines starting with ``#`` are comments; the separator is a comma, a semicolon
or whitespace, taken from the first data line; a first line with letters is a header naming the columns
(``t``/``time``/``timestamp``/``t_us``, ``x``, ``y``, ``p``/``pol``/``polarity``/``on``; faery's ``x@W``,
``y@H`` also give the sensor size), else the order is ``t x y p``. Integer times are µs, decimal times
are seconds (v2e writes float seconds); a column named ``*_us`` is µs either way. ``p > 0`` is ON (so
both 0/1 and -1/+1 work). Rows that do not parse as numbers are skipped and counted
(``csv_rows_unparsable``). Read in chunks with pandas' C parser.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evprep.errors import FormatError

CSV_CHUNK_ROWS = 1 << 20
PACKET_DTYPE = np.dtype([("t", "<u8"), ("x", "<u2"), ("y", "<u2"), ("on", "?")])
COLUMN_NAMES = {
    "t": ("t", "time", "timestamp", "ts", "t_us", "timestamp_us", "time_us"),
    "x": ("x",),
    "y": ("y",),
    "p": ("p", "pol", "polarity", "on"),
}


def _layout(path: Path) -> tuple[str, list[int] | None, list[str] | None, int]:
    """(separator regex, header-less column order or None, header names or None, lines before the data)."""
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        skipped = 0
        for line in fh:
            if line.strip() and not line.lstrip().startswith("#"):
                break
            skipped += 1
        else:
            raise FormatError("the CSV file has no data lines", path=path)
    sep = "," if "," in line else ";" if ";" in line else r"\s+"
    cells = [c.strip() for c in re.split(sep, line.strip())]
    if re.search(r"[a-df-zA-DF-Z_]", line):  # letters other than an exponent's e: a header line
        names = [c.lower() for c in cells]
        return sep, None, names, skipped
    if len(cells) < 4:
        raise FormatError(f"line {skipped + 1}: expected 4 columns t x y p, got {len(cells)}", path=path)
    return sep, [0, 1, 2, 3], None, skipped


def csv_sensor_size(path: Path) -> tuple[int, int] | None:
    """The size faery writes into its CSV header (``t,x@320,y@240,on``), else None."""
    _sep, _order, names, _skipped = _layout(path)
    found = {m.group(1): int(m.group(2)) for n in names or [] if (m := re.fullmatch(r"([xy])@(\d+)", n))}
    return (found["x"], found["y"]) if "x" in found and "y" in found else None


def _columns_from_header(path: Path, names: list[str]) -> tuple[list[int], bool]:
    names = [re.sub(r"@\d+$", "", n) for n in names]  # faery's x@WIDTH, y@HEIGHT
    idx: list[int] = []
    for key, aliases in COLUMN_NAMES.items():
        found = next((i for i, n in enumerate(names) if n in aliases), None)
        if found is None:
            raise FormatError(f"CSV header {','.join(names)} has no {key} column (expected one of "
                              f"{', '.join(aliases)})", path=path)
        idx.append(found)
    return idx, names[idx[0]].endswith("_us")


def csv_packets(path: Path, counts: dict[str, int]) -> Iterator[np.ndarray]:
    """Structured ``t x y on`` packets of a text event file (``counts`` gets ``csv_rows_unparsable``)."""
    import pandas as pd

    sep, order, names, skipped = _layout(path)
    micro = False
    if names is not None:
        order, micro = _columns_from_header(path, names)
        skipped += 1
    counts.setdefault("csv_rows_unparsable", 0)
    seconds: bool | None = None
    reader = pd.read_csv(
        path, sep=sep, header=None, skiprows=skipped, comment="#", usecols=order, chunksize=CSV_CHUNK_ROWS,
        engine="c", on_bad_lines="skip", skipinitialspace=True,
    )
    for frame in reader:
        cols = [pd.to_numeric(frame[i], errors="coerce").to_numpy() for i in order]
        t, x, y, p = cols
        bad = np.zeros(len(t), bool)
        for col in cols:
            bad |= np.isnan(col.astype(np.float64))
        bad |= (x < 0) | (y < 0) | (t < 0)
        if bad.any():
            counts["csv_rows_unparsable"] += int(bad.sum())
            t, x, y, p = t[~bad], x[~bad], y[~bad], p[~bad]
        if seconds is None and len(t):
            seconds = not micro and t.dtype.kind == "f" and not np.all(t == np.rint(t))
        out = np.empty(len(t), dtype=PACKET_DTYPE)
        out["t"] = np.rint(t * 1e6) if seconds else t
        out["x"], out["y"], out["on"] = x, y, p > 0
        yield out
