"""v2e's ``--dvs_text`` layout: ``#`` header lines, then one ``t x y p`` line per event.

t is in seconds from the first frame, printed from a float32 value as v2e does (e.g.
``0.044999998062849045``); p is 1 = ON, 0 = OFF. Written under ``<name>.partial``, renamed when complete.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from evprep.atomic import PartialFileWriter
from evprep.errors import FormatError
from evprep.events import EventChunk

HEADER = ("#!events.txt", "# This is a text DVS created by evprep (v2e layout)",
          "# Format is time (float s), x, y, polarity (0=off, 1=on) as specified by the RPG events.txt format")


class V2eTextWriter(PartialFileWriter):
    def __init__(self, path: str | os.PathLike[str], *, t_origin_us: int, overwrite: bool = False) -> None:
        partial = self._start(Path(path), overwrite)
        self.t_origin_us = int(t_origin_us)
        self._fh = partial.open("w", encoding="ascii", newline="\n")
        self._fh.write("\n".join(HEADER) + "\n")
        self.n_events = 0

    def add_events(self, chunk: EventChunk) -> None:
        if not len(chunk):
            return
        seconds = ((chunk.t - self.t_origin_us) / 1e6).astype(np.float32).astype(np.float64)
        # repr of the float32-derived double, as v2e prints it; one join per chunk, not a loop per event.
        lines = [f"{t!r} {x} {y} {p}" for t, x, y, p in
                 zip(seconds.tolist(), chunk.x.tolist(), chunk.y.tolist(), chunk.p.tolist(), strict=True)]
        self._fh.write("\n".join(lines) + "\n")
        self.n_events += len(chunk)

    def _close_handle(self) -> None:
        self._fh.close()

    def commit(self) -> Path:
        return self._publish()


def read_v2e_text(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t seconds float64, x, y, p) of a v2e text file (4 or 5 columns; the 5th, a noise label, is ignored)."""
    path = Path(path)
    ts, xs, ys, ps = [], [], [], []
    with path.open(encoding="ascii", errors="replace") as fh:
        for number, line in enumerate(fh, start=1):
            if not line.strip() or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) not in (4, 5):
                raise FormatError(f"expected 't x y p', got {len(parts)} fields", path=path, where=f"line {number}")
            try:
                ts.append(float(parts[0]))
                xs.append(int(parts[1]))
                ys.append(int(parts[2]))
                ps.append(int(parts[3]))
            except ValueError as err:
                raise FormatError(f"not a number: {err}", path=path, where=f"line {number}") from None
    return np.array(ts), np.array(xs, np.uint16), np.array(ys, np.uint16), np.array(ps, np.uint8)
