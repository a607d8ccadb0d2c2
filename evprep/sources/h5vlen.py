"""Fast reads of vlen uint8 cells (DDD17's ``dvs/data``) straight from the HDF5 global heap.

h5py allocates and copies one numpy array per vlen cell through the HDF5 library, which dominates the
cost of decoding DDD17 packets. :class:`DirectRows` reads the heap ids of a row batch from the dataset's
chunk with h5py, then the heap collections themselves with plain file reads, caching collections.
Anything that does not look as expected raises ``_HeapMismatch`` internally and that batch falls back to
:class:`H5pyRows`, which is always correct; a test compares both readers cell by cell.
"""

from __future__ import annotations

import os
import struct
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

#: An HDF5 variable-length element as stored in a chunk: sequence length, then the global heap ID
#: (address of the heap collection, index of the object in it) — HDF5 file format spec III.E.
VLEN_ELEMENT_DTYPE = np.dtype([("length", "<u4"), ("collection", "<u8"), ("index", "<u4")])
GCOL_HEADER = 16  # "GCOL", version, 3 reserved bytes, collection size (8)
GCOL_OBJECT_HEADER = 16  # object index (2), reference count (2), reserved (4), object size (8)
COLLECTION_CACHE_BYTES = 8 << 20
GCOL_MIN_SIZE = 4096  # HDF5's smallest collection: smaller objects always share one


_OBJECT_HEADER = struct.Struct("<HHIQ")
_EMPTY = np.empty(0, np.uint8)
_EMPTY.flags.writeable = False


@dataclass(frozen=True)
class _Collection:
    """A parsed global heap collection: its bytes and where each object is (index → offset, size)."""

    raw: bytes
    objects: dict[int, tuple[int, int]]


class _HeapMismatch(Exception):
    """The file is not laid out as the direct reader expects; the caller falls back to h5py."""


class H5pyRows:
    """``dvs/data`` cells through h5py (always correct; one allocation and copy per cell).

    A cell HDF5 cannot read (a damaged heap collection) is returned empty and remembered (both passes
    meet it; it is counted once); the caller then counts its packet as damaged and goes on.
    """

    def __init__(self, path: Path, ds: h5py.Dataset) -> None:
        self.path = path
        self.ds = ds
        self._unreadable: set[tuple[int, int]] = set()

    @property
    def unreadable(self) -> int:
        return len(self._unreadable)

    def close(self) -> None:
        """Nothing to release: the dataset belongs to the open file."""

    def _one(self, row: int, col: int) -> np.ndarray:
        try:
            return self.ds[row, col]
        except OSError:
            self._unreadable.add((row, col))
            return _EMPTY

    def cells(self, lo: int, hi: int, col: int) -> list[np.ndarray]:
        try:
            return list(self.ds[lo:hi, col])
        except OSError:  # one bad cell fails the whole selection: read row by row to isolate it
            return [self._one(row, col) for row in range(lo, hi)]

    def pick(self, rows: np.ndarray, col: int) -> list[np.ndarray]:
        if len(rows) == 0:
            return []
        try:
            return list(self.ds[np.asarray(rows, np.int64), col])
        except OSError:
            return [self._one(int(row), col) for row in rows]

    def fixed(self, rows: np.ndarray, col: int, size: int) -> tuple[np.ndarray, np.ndarray]:
        """(which rows have a cell of exactly ``size`` bytes, those cells back to back)."""
        cells = self.pick(rows, col)
        good = np.fromiter((len(c) == size for c in cells), dtype=bool, count=len(cells))
        return good, np.frombuffer(b"".join(c for c, g in zip(cells, good, strict=True) if g), np.uint8)

    def joined(self, rows: np.ndarray, col: int) -> tuple[np.ndarray, np.ndarray]:
        """The cells of ``rows`` concatenated into one buffer, and each cell's length."""
        cells = self.pick(rows, col)
        lengths = np.fromiter((len(c) for c in cells), dtype=np.int64, count=len(cells))
        return (np.concatenate(cells) if cells else _EMPTY), lengths


class DirectRows(H5pyRows):
    """``dvs/data`` cells read straight from the file's global heap, bypassing h5py's per-cell conversion.

    DDD files are uncompressed and chunked (128 rows), so a chunk's bytes are its cells' heap IDs. A
    large packet body (≥ 4 KiB) usually fills a heap collection of its own and costs one ``pread``;
    smaller objects (ASCII times, headers, small bodies) share collections, which are read and parsed
    once and kept in a small LRU cache. No per-cell allocation in HDF5 and h5py, and the bodies of a
    batch are joined with one copy. Anything unexpected (a missing ``GCOL`` signature or version, an
    object that is not where its ID says) raises :class:`_HeapMismatch`, and that batch is read through
    h5py instead (counted in ``fallbacks``).
    """

    def __init__(self, path: Path, ds: h5py.Dataset, base: int) -> None:
        super().__init__(path, ds)
        self.base = base
        self.chunk_rows = int(ds.chunks[0])
        self._fd = os.open(path, os.O_RDONLY)
        self._chunk_lo = -1
        self._chunk: np.ndarray | None = None
        # Small collections hold the ASCII times and headers of many rows: keep the last few parsed.
        self._collections: OrderedDict[int, _Collection] = OrderedDict()
        self._cached_bytes = 0
        self.fallbacks = 0  # batches read through h5py because the heap was not as expected
        self._speculate = True  # read a body as the sole object of its collection (one pread)?

    @classmethod
    def open(cls, path: Path, h5: h5py.File, ds: h5py.Dataset) -> H5pyRows:
        """The direct reader when the layout allows it (chunked, no filters, 8-byte addresses), else h5py."""
        try:
            simple = (ds.chunks is not None and ds.chunks[1] == 3 and ds.id.get_create_plist().get_nfilters() == 0
                      and h5.id.get_create_plist().get_sizes() == (8, 8))
            base = int(h5.id.get_create_plist().get_userblock())
        except (AttributeError, RuntimeError, ValueError):  # pragma: no cover - very old h5py/HDF5
            simple, base = False, 0
        return cls(path, ds, base) if simple else H5pyRows(path, ds)

    def close(self) -> None:
        os.close(self._fd)

    def _elements(self, row: int) -> np.ndarray | None:
        lo = row - row % self.chunk_rows
        if lo != self._chunk_lo:
            info = self.ds.id.get_chunk_info_by_coord((lo, 0))
            if info.byte_offset is None:
                self._chunk = None
            else:
                raw = os.pread(self._fd, info.size, info.byte_offset)
                if len(raw) != self.chunk_rows * 3 * VLEN_ELEMENT_DTYPE.itemsize:
                    raise _HeapMismatch
                self._chunk = np.frombuffer(raw, VLEN_ELEMENT_DTYPE).reshape(self.chunk_rows, 3)
            self._chunk_lo = lo
        return self._chunk

    def _collection(self, address: int) -> _Collection:
        found = self._collections.get(address)
        if found is not None:
            self._collections.move_to_end(address)
            return found
        head = os.pread(self._fd, GCOL_HEADER, self.base + address)
        if len(head) != GCOL_HEADER or head[:4] != b"GCOL" or head[4] != 1:
            raise _HeapMismatch
        size = int.from_bytes(head[8:16], "little")
        raw = os.pread(self._fd, size, self.base + address)
        if len(raw) != size:
            raise _HeapMismatch
        objects: dict[int, tuple[int, int]] = {}
        off = GCOL_HEADER
        unpack = _OBJECT_HEADER.unpack_from
        while off + GCOL_OBJECT_HEADER <= size:
            index, _refs, _reserved, length = unpack(raw, off)
            if index == 0:  # free space: the end of the objects
                break
            objects[index] = (off + GCOL_OBJECT_HEADER, length)
            off += GCOL_OBJECT_HEADER + ((length + 7) & ~7)
        # Least recently used first out, bounded in bytes (collections are 4 KiB to a frame's 180 KB).
        found = _Collection(raw, objects)
        self._collections[address] = found
        self._cached_bytes += size
        while self._cached_bytes > COLLECTION_CACHE_BYTES and len(self._collections) > 1:
            _addr, old = self._collections.popitem(last=False)
            self._cached_bytes -= len(old.raw)
        return found

    def _cell(self, length: int, address: int, index: int) -> tuple[bytes, int]:
        """The bytes holding one cell and the cell's offset in them."""
        found = self._collections.get(address)
        if found is None and self._speculate and length >= GCOL_MIN_SIZE:
            # A large packet body is the only object of its collection: one read gets header and data.
            raw = os.pread(self._fd, GCOL_HEADER + GCOL_OBJECT_HEADER + length, self.base + address)
            if len(raw) == GCOL_HEADER + GCOL_OBJECT_HEADER + length and raw[:5] == b"GCOL\x01":
                obj_index, _refs, _reserved, obj_size = _OBJECT_HEADER.unpack_from(raw, GCOL_HEADER)
                if obj_index == index and obj_size == length:
                    return raw, GCOL_HEADER + GCOL_OBJECT_HEADER
            # Small bodies share collections: stop guessing until a large body comes along.
            self._speculate = False
        if found is None:
            found = self._collection(address)
            if len(found.objects) == 1 and length >= GCOL_MIN_SIZE:
                self._speculate = True
        where = found.objects.get(index)
        if where is None or where[1] != length:
            raise _HeapMismatch
        return found.raw, where[0]

    def _heap_ids(self, rows: list[int], col: int) -> Iterator[tuple[int, int, int]]:
        """(length, collection address, object index) of each cell, chunk by chunk, as plain ints."""
        i = 0
        while i < len(rows):
            lo = rows[i] - rows[i] % self.chunk_rows
            j = i
            while j < len(rows) and rows[j] - lo < self.chunk_rows:
                j += 1
            elements = self._elements(rows[i])
            if elements is None:
                yield from ((0, 0, 0) for _ in range(j - i))
            else:
                sel = elements[np.asarray(rows[i:j]) - lo, col]
                yield from zip(sel["length"].tolist(), sel["collection"].tolist(), sel["index"].tolist(),
                               strict=True)
            i = j

    def _direct(self, rows: Iterable[int], col: int) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        for length, address, index in self._heap_ids(list(rows), col):
            if length == 0:
                out.append(_EMPTY)
                continue
            raw, off = self._cell(length, address, index)
            out.append(np.frombuffer(raw, np.uint8, count=length, offset=off))
        return out

    def fixed(self, rows: np.ndarray, col: int, size: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            good, pieces = [], []
            for length, address, index in self._heap_ids([int(r) for r in rows], col):
                ok = length == size
                good.append(ok)
                if ok:
                    raw, off = self._cell(length, address, index)
                    pieces.append(memoryview(raw)[off : off + length])
            return np.array(good, bool), np.frombuffer(b"".join(pieces), np.uint8)
        except (_HeapMismatch, OSError):
            self._chunk_lo = -1
            self.fallbacks += 1
            return super().fixed(rows, col, size)

    def joined(self, rows: np.ndarray, col: int) -> tuple[np.ndarray, np.ndarray]:
        try:
            pieces: list[memoryview] = []
            lengths = []
            for length, address, index in self._heap_ids([int(r) for r in rows], col):
                lengths.append(length)
                if length:
                    raw, off = self._cell(length, address, index)
                    pieces.append(memoryview(raw)[off : off + length])
            # One copy from the read buffers into the batch buffer, and no numpy object per cell.
            return np.frombuffer(b"".join(pieces), np.uint8), np.array(lengths, np.int64)
        except (_HeapMismatch, OSError):
            self._chunk_lo = -1
            self.fallbacks += 1
            return super().joined(rows, col)

    def cells(self, lo: int, hi: int, col: int) -> list[np.ndarray]:
        try:
            return self._direct(range(lo, hi), col)
        except (_HeapMismatch, OSError):
            self._chunk_lo = -1
            self.fallbacks += 1
            return super().cells(lo, hi, col)

    def pick(self, rows: np.ndarray, col: int) -> list[np.ndarray]:
        try:
            return self._direct((int(r) for r in rows), col)
        except (_HeapMismatch, OSError):
            self._chunk_lo = -1
            self.fallbacks += 1
            return super().pick(rows, col)
