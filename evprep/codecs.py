"""HDF5 codec names and their filters, shared by recordings, shards and emulator outputs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import hdf5plugin


@dataclass(frozen=True)
class Codec:
    """An HDF5 filter choice for the event and frame datasets."""

    name: str
    needs_hdf5plugin: bool

    def dataset_kwargs(self) -> dict[str, Any]:
        if self.name == "none":
            return {}
        if self.name == "lzf":
            return {"compression": "lzf", "shuffle": True}
        if self.name.startswith("gzip-"):
            return {"compression": "gzip", "compression_opts": int(self.name.split("-")[1]), "shuffle": True}
        if self.name.startswith("blosc-"):
            # Levels and bit-shuffle picked by pipelines/bench/bench_mvsec.py: bit-shuffle packs the
            # slowly varying x/y/t columns tighter than byte-shuffle and is faster too.
            cname = self.name.split("-", 1)[1]
            level = {"lz4": 3, "zstd": 1}[cname]
            return dict(hdf5plugin.Blosc(cname=cname, clevel=level, shuffle=hdf5plugin.Blosc.BITSHUFFLE))
        raise ValueError(self.name)


CODECS: dict[str, Codec] = {
    c.name: c
    for c in (
        Codec("none", False),
        Codec("lzf", False),
        Codec("gzip-1", False),
        Codec("gzip-4", False),
        Codec("blosc-lz4", True),
        Codec("blosc-zstd", True),
    )
}
#: Chosen by pipelines/bench/bench_mvsec.py (its codec table: write rate and bytes per event of each codec).
DEFAULT_CODEC = "blosc-lz4"
