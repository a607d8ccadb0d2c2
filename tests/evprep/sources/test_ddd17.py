import struct
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from evprep.cli import main
from evprep.convert import convert
from evprep.errors import FormatError, SourceError
from evprep.events import EventChunk
from evprep.recording import Recording
from evprep.sources.ddd17 import HEADER_DTYPE, TS_OVERFLOW_SHIFT, Ddd17Source
from evprep.sources.h5vlen import VLEN_ELEMENT_DTYPE, DirectRows
from evprep.synth.ddd17_writer import (
    VEHICLE_CHANNELS,
    DddFileWriter,
    Epoch,
    packet_header,
    polarity_packet,
    write_ddd17,
)
from tests.evprep.sources.helpers import assert_events_equal

T0 = 1_487_350_455_123_457  # µs, a DDD17-era host time, not on a millisecond boundary
LAT0, LON0 = 47.377, 8.542  # Zurich, UTM 32T


def make_events(n: int = 60_000, seconds: float = 4.0, seed: int = 0) -> EventChunk:
    rng = np.random.default_rng(seed)
    t = np.sort(T0 + rng.integers(0, int(seconds * 1e6), n)).astype(np.int64)
    return EventChunk.from_arrays(rng.integers(0, 346, n), rng.integers(0, 260, n), t, rng.integers(0, 2, n))


def gps_for(events: EventChunk, hz: float = 40.0) -> dict[str, np.ndarray]:
    t = np.arange(int(events.t[0]) - 1_000_000, int(events.t[-1]) + 2_000_000, int(1e6 / hz), dtype=np.int64)
    k = np.linspace(0, 1, len(t))
    return {"gps_t": t, "gps_lat": LAT0 + 0.004 * k, "gps_lon": LON0 + 0.006 * k}


def frames_for(n: int = 6, seed: int = 1) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(T0 + 300_000 + k * 500_000, rng.integers(0, 256, (260, 346), dtype=np.uint8)) for k in range(n)]


def open_converted(tmp_path: Path, path: Path, **kw: object) -> tuple[Recording, Ddd17Source]:
    src = Ddd17Source(path)
    try:
        convert(src, tmp_path / "out.h5", progress=False, source_files=[path], overwrite=True, **kw)
    finally:
        src.close()
    return Recording(tmp_path / "out.h5"), src


# -- the writer is faithful to the recorder -------------------------------------------------------------
def test_writer_layout_is_the_recorders(tmp_path):
    ev = make_events()
    written = write_ddd17(tmp_path / "rec1487350455.hdf5", ev, frames=frames_for(), **gps_for(ev))
    with h5py.File(written.path, "r") as h5:
        assert set(h5.keys()) == {"dvs", *VEHICLE_CHANNELS}
        data, ts = h5["dvs/data"], h5["dvs/timestamp"]
        assert data.chunks == (128, 3) and data.maxshape == (None, 3) and data.compression is None
        assert h5py.check_vlen_dtype(data.dtype) == np.dtype(np.uint8)
        assert data.shape[0] % 2048 == 0 and ts[-1] == 0
        n = written.packets
        assert n % 128 == 0 and ts[n - 1] > 0 and np.all(ts[n:] == 0)
        row = data[5]
        assert bytes(row[0]).isdigit() and int(bytes(row[0])) == ts[5]
        assert len(row[1]) == 28
        hdr = np.frombuffer(bytes(row[1]), HEADER_DTYPE)[0]
        assert len(row[2]) == hdr["capacity"] * hdr["size"]
        assert all(len(x) == 0 for x in data[n])  # the zero tail: empty vlen rows
        lat = h5["latitude"]
        assert lat["data"].shape[1] == 2 and lat["data"].chunks == (128, 2) and lat["data"].shape[0] % 2048 == 0
        kept = int((lat["timestamp"][:] > 0).sum())
        assert kept % 128 == 0 and np.array_equal(lat["data"][:kept, 0], lat["timestamp"][:kept])


# -- round trips ----------------------------------------------------------------------------------------
def test_round_trip_events_frames_and_gps_across_a_timestamp_wrap(tmp_path):
    ev = make_events()
    frames = frames_for()
    written = write_ddd17(tmp_path / "rec.hdf5", ev, frames=frames, capacity_slack=16, **gps_for(ev))
    rec, src = open_converted(tmp_path, written.path)
    with rec:
        assert_events_equal(EventChunk.concatenate(rec.iter_events()), written.events)
        # Only the rows of the last incomplete 128-row block were lost: the stored events are a prefix.
        assert 0.5 * len(ev) < len(written.events) < len(ev)
        assert_events_equal(written.events, ev[: len(written.events)])
        assert rec.n_frames == len(written.frames) == len(frames)
        for i, (t, img) in enumerate(written.frames):
            assert rec.frame_times()[i] == t and np.array_equal(rec.frame(i), img)
        track = rec.poses()
        assert np.array_equal(track.t, written.gps_t)
        assert np.allclose(track.lat, written.gps_lat) and np.allclose(track.lon, written.gps_lon)
        assert rec.crs == "EPSG:32632" and rec.source_format == "ddd17"
        counts = rec.counts
    assert counts["timestamp_wraps"] == 1  # the default epoch wraps the 31-bit device clock
    assert counts["packets_imu"] > 0 and counts["gps_fixes_zero"] == 3
    assert counts["dvs_rows_zero_tail"] == 2048 * ((written.packets // 2048) + 1) - written.packets
    assert src.epochs[0].offset_us == written.epochs[0].offset and src.epochs[0].spread_us == 0


def test_no_frames_option_and_chunk_bound(tmp_path):
    ev = make_events(20_000)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, frames=frames_for(2), **gps_for(ev))
    src = Ddd17Source(written.path)
    sizes = [len(c) for c in src.events(chunk=3000)]
    assert max(sizes) == 3000 and sum(sizes) == len(written.events)
    src.close()
    rec, _ = open_converted(tmp_path, written.path, frames=False)
    with rec:
        assert rec.n_frames == 0 and rec.n_events == len(written.events)


def reference_decode(path: Path, offset: int) -> EventChunk:
    """A plain per-row decode written from formats.md §2.3–2.5 (no batching), to check the vectorised one."""
    xs, ys, ts, ps = [], [], [], []
    with h5py.File(path, "r") as h5:
        data, stamps = h5["dvs/data"], h5["dvs/timestamp"]
        for i in range(data.shape[0]):
            if stamps[i] == 0:
                continue
            _host, header, body = data[i]
            etype, _src, size, _tso, overflow, _cap, number, _valid = struct.unpack("<hhiiiiii", bytes(header))
            if etype != 1:
                continue
            for k in range(number):
                word, stamp = struct.unpack_from("<Ii", bytes(body), k * size)
                if word & 1:
                    xs.append(word >> 17)
                    ys.append((word >> 2) & 0x7FFF)
                    ps.append((word >> 1) & 1)
                    ts.append(((overflow << 31) | stamp) + offset)
    return EventChunk.from_arrays(xs, ys, ts, ps)


def test_vectorised_decode_equals_a_per_event_reference(tmp_path):
    ev = make_events(8000, seconds=2.0)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, capacity_slack=5, packet_us=3000, **gps_for(ev))
    src = Ddd17Source(written.path, row_batch=64)
    fast = EventChunk.concatenate(src.events())
    assert_events_equal(fast, reference_decode(written.path, src.epochs[0].offset_us))


def test_clock_alignment_recovers_a_known_offset_with_jitter(tmp_path):
    ev = make_events(80_000, seconds=6.0)
    rng = np.random.default_rng(3)
    n_packets = 10_000  # more than the drive has; the writer takes one value per packet
    delay = rng.normal(0, 400, n_packets).astype(np.int64)
    hiccup = rng.random(n_packets) < 0.05  # USB hiccups: a few packets arrive tens of ms late
    delay[hiccup] += rng.integers(20_000, 80_000, int(hiccup.sum()))
    device_start = 123_456_789
    epoch = Epoch(T0 - 2_000_000, device_start)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, epochs=[epoch], host_delay_us=delay, packet_us=2000,
                          **gps_for(ev))
    src = Ddd17Source(written.path, clock_samples=10_000)
    (found,) = src.epochs
    assert found.packets > 1000
    assert abs(found.offset_us - epoch.offset) < 100
    assert 150 < found.spread_us < 450  # the MAD of N(0, 400 µs) is about 270 µs
    back = EventChunk.concatenate(src.events())
    assert np.abs(back.t - written.events.t).max() < 100


def test_a_timestamp_reset_starts_a_new_clock_epoch(tmp_path):
    ev = make_events(50_000, seconds=4.0)
    epochs = [Epoch(T0 - 1_000_000, 5_000_000), Epoch(T0 + 2_000_000, 0)]
    written = write_ddd17(tmp_path / "rec.hdf5", ev, epochs=epochs, frames=frames_for(6), **gps_for(ev))
    rec, src = open_converted(tmp_path, written.path)
    with rec:
        assert_events_equal(EventChunk.concatenate(rec.iter_events()), written.events)
        # frames on both sides of the reset keep their host times
        assert rec.frame_times().tolist() == [t for t, _ in written.frames] and len(written.frames) == 6
        counts = rec.counts
    assert counts["timestamp_resets"] == 1
    assert [e.offset_us for e in src.epochs] == [epochs[0].offset, epochs[1].offset]


# -- damaged packets are skipped and counted -------------------------------------------------------------
def pol(k: int, n: int = 10) -> tuple[int, bytes, bytes]:
    """Host time, header and body of the k-th good polarity packet (n events, 1 ms apart per packet)."""
    device = 1_000_000 + k * 1000 + np.arange(n, dtype=np.int64)
    x = (np.arange(n) * 7 + k) % 346
    header, body = polarity_packet(x, (np.arange(n) + k) % 260, np.arange(n) % 2, device)
    return T0 + k * 1000 + n, header, body


def write_rows(path: Path, rows: list[tuple[int, bytes, bytes, bytes]], *, gps: bool = True,
               lat: float = LAT0) -> None:
    """Rows as given, padded with good packets to a whole number of 128-row blocks; GPS fixes 40 Hz."""
    with DddFileWriter(path) as w:
        for host, row0, header, body in rows:
            w.add_row(host, row0, header, body)
        k = len(rows)
        while k % 128:
            host, header, body = pol(k)
            w.add_row(host, str(host).encode(), header, body)
            k += 1
        if gps:
            for i in range(256):
                t = T0 - 1_000_000 + i * 25_000
                w.add_value("latitude", t, lat + i * 1e-5 if lat else 0.0)
                w.add_value("longitude", t + 2000, LON0 + i * 1e-5 if lat else 0.0)


def good_rows(n: int) -> list[tuple[int, bytes, bytes, bytes]]:
    out = []
    for k in range(n):
        host, header, body = pol(k)
        out.append((host, str(host).encode(), header, body))
    return out


def test_damaged_packets_are_skipped_and_counted(tmp_path):
    rows = good_rows(128)
    host, header, body = pol(10)
    rows[10] = (host, rows[10][1], header, body[:-5])  # truncated body
    host, _h, body = pol(20)
    rows[20] = (host, rows[20][1], packet_header(1, 8, 0, 10, 11, 11), body)  # number > capacity
    host, _h, body = pol(30)
    rows[30] = (host, rows[30][1], packet_header(1, 12, 0, 10, 10, 10), body)  # wrong event size
    host, _h, body = pol(40)
    rows[40] = (host, rows[40][1], packet_header(7, 8, 0, 10, 10, 10), body)  # unknown event type
    host, header, body = pol(50)
    rows[50] = (host, rows[50][1], header[:27], body)  # short header
    host, header, body = pol(60)
    rows[60] = (host, rows[60][1], header, body + b"\0" * 8)  # body longer than capacity × size
    words = np.frombuffer(pol(70)[2], "<u4").copy().reshape(-1, 2)
    words[:3, 0] &= ~np.uint32(1)  # three events marked invalid
    words[3, 0] = (400 << 17) | (words[3, 0] & 0x1FFFF)  # x outside the sensor
    words[4, 0] |= 1 << 16  # y's top bit: y ≥ 16384
    rows[70] = (rows[70][0], rows[70][1], rows[70][2], words.tobytes())
    path = tmp_path / "rec.hdf5"
    write_rows(path, rows)
    rec, _ = open_converted(tmp_path, path)
    with rec:
        counts = rec.counts
        n = rec.n_events
    assert counts["packets_truncated"] == 1
    assert counts["packets_size_mismatch"] == 3
    assert counts["packets_unknown_type"] == 1
    assert counts["packets_bad_header"] == 1
    assert counts["events_invalid"] == 3 and counts["events_out_of_bounds"] == 2
    assert n == 128 * 10 - 6 * 10 - 5


def test_unparsable_ascii_host_time_falls_back_to_the_timestamp_dataset(tmp_path):
    rows = good_rows(128)
    rows = [(h, b"not-a-time", hd, b) for h, _r, hd, b in rows]
    path = tmp_path / "rec.hdf5"
    write_rows(path, rows)
    src = Ddd17Source(path, clock_samples=128)
    assert src.epochs[0].offset_us == T0 - 999_999  # pol(): host = last event on the device clock + T0 - 999_999
    assert src.counts()["dvs_host_time_unparsable"] == 128


def test_gps_host_time_going_back_is_sorted_and_counted(tmp_path):
    path = tmp_path / "rec.hdf5"
    write_rows(path, good_rows(128))
    with h5py.File(path, "r+") as h5:
        for name in ("latitude", "longitude"):
            ts = h5[f"{name}/timestamp"]
            t = ts[:]
            t[[10, 11]] = t[[11, 10]]
            ts[:] = t
    src = Ddd17Source(path)
    track = src.poses()
    assert np.all(np.diff(track.t) > 0) and len(track) == 256
    assert src.counts()["gps_host_time_backwards"] == 2


# -- unusable files are one-line errors -------------------------------------------------------------------
def test_file_without_dvs(tmp_path):
    path = tmp_path / "rec.hdf5"
    with h5py.File(path, "w") as h5:
        for name in ("latitude", "longitude"):
            h5.create_dataset(f"{name}/data", data=np.zeros((2048, 2)))
            h5.create_dataset(f"{name}/timestamp", data=np.zeros(2048, np.int64))
    with pytest.raises(SourceError) as err:
        Ddd17Source(path)
    assert str(err.value) == (
        f"{path}: no dvs/data and dvs/timestamp: not a DDD17/DDD20 recording (the file has: latitude, longitude)"
    )


def test_file_without_gps_channels(tmp_path):
    path = tmp_path / "rec.hdf5"
    with DddFileWriter(path, channels=("vehicle_speed",)) as w:
        for host, row0, header, body in good_rows(128):
            w.add_row(host, row0, header, body)
    src = Ddd17Source(path)
    with pytest.raises(SourceError) as err:
        src.poses()
    assert str(err.value) == (
        f"{path}: no latitude and no longitude channel: the GPS is needed to place the drive "
        "(the file has: dvs, vehicle_speed)"
    )


def test_gps_never_valid(tmp_path):
    path = tmp_path / "rec.hdf5"
    write_rows(path, good_rows(128), lat=0.0)
    with pytest.raises(SourceError) as err:
        Ddd17Source(path).poses()
    assert str(err.value) == (
        f"{path}: latitude/longitude: GPS never valid (0 usable fixes of 256 rows: 256 at (0,0), 0 unpaired, "
        "0 out of range)"
    )


def test_gps_channels_with_only_the_zero_tail(tmp_path):
    path = tmp_path / "rec.hdf5"
    write_rows(path, good_rows(128), gps=False)
    with pytest.raises(SourceError) as err:
        Ddd17Source(path).poses()
    assert str(err.value) == f"{path}: latitude/longitude: GPS never valid (no rows before the zero tail)"


def test_not_hdf5_and_wrong_dvs_layout(tmp_path):
    path = tmp_path / "rec.hdf5"
    path.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(FormatError) as err:
        Ddd17Source(path)
    assert str(err.value) == f"{path}: not a readable HDF5 file (damaged or truncated)"
    with h5py.File(path, "w") as h5:
        h5.create_dataset("dvs/data", data=np.zeros((4, 3), np.uint8))
        h5.create_dataset("dvs/timestamp", data=np.zeros(4, np.int64))
    with pytest.raises(FormatError) as err:
        Ddd17Source(path)
    assert str(err.value) == f"{path}: dvs/data is (4, 3) uint8, expected (N, 3) variable-length uint8 packets"


def test_no_readable_polarity_packet(tmp_path):
    path = tmp_path / "rec.hdf5"
    rows = [(h, r, packet_header(3, 36, 0, 1, 1, 1), b"\0" * 36) for h, r, _hd, _b in good_rows(128)]
    with DddFileWriter(path) as w:
        for row in rows:
            w.add_row(*row)
    with pytest.raises(SourceError) as err:
        list(Ddd17Source(path).events())
    assert str(err.value) == (
        f"{path}: dvs/data: no readable polarity packet among 128 packet rows; nothing to align the device clock with"
    )


# -- command line ---------------------------------------------------------------------------------------
def test_cli_convert_ddd17(tmp_path):
    ev = make_events(20_000)
    written = write_ddd17(tmp_path / "rec1487350455.hdf5", ev, frames=frames_for(2), **gps_for(ev))
    out = tmp_path / "drive.h5"
    result = CliRunner().invoke(main, ["convert", "ddd17", str(written.path), "-o", str(out), "-q"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == f"wrote {out}"
    offset = written.epochs[0].offset
    assert lines[-1] == (f"  device clock → host: offset {offset / 1e6:.6f} s (spread 0 µs over "
                         f"{Ddd17Source(written.path).epochs[0].packets} packets, from row 0)")
    with Recording(out) as rec:
        assert rec.n_events == len(written.events) and rec.n_frames == 2
        assert '"clock_offset_us": ' + str(offset) in rec.attrs["source"]


def test_cli_convert_ddd17_errors(tmp_path):
    missing = tmp_path / "nope.hdf5"
    result = CliRunner().invoke(main, ["convert", "ddd17", str(missing), "-o", str(tmp_path / "o.h5")])
    assert result.exit_code == 1 and result.output == f"Error: {missing}: no such file\n"
    path = tmp_path / "rec.hdf5"
    with h5py.File(path, "w") as h5:
        h5.create_group("vehicle_speed")
    result = CliRunner().invoke(main, ["convert", "ddd17", str(path), "-o", str(tmp_path / "o.h5")])
    assert result.exit_code == 1
    assert result.output == (
        f"Error: {path}: no dvs/data and dvs/timestamp: not a DDD17/DDD20 recording (the file has: vehicle_speed)\n"
    )
    assert not (tmp_path / "o.h5").exists()


def test_device_time_uses_the_overflow_counter():
    device = np.array([(3 << TS_OVERFLOW_SHIFT) + 17, (3 << TS_OVERFLOW_SHIFT) + 99], np.int64)
    header, body = polarity_packet(np.array([1, 2]), np.array([3, 4]), np.array([1, 0]), device)
    hdr = np.frombuffer(header, HEADER_DTYPE)[0]
    assert hdr["ts_overflow"] == 3 and hdr["type"] == 1 and hdr["size"] == 8 and hdr["ts_offset"] == 4
    words = np.frombuffer(body, "<u4").reshape(-1, 2)
    assert words[:, 1].tolist() == [17, 99]
    assert words[0, 0] == (1 << 17) | (3 << 2) | (1 << 1) | 1


# -- the direct heap reader ---------------------------------------------------------------------------------
def test_direct_heap_reader_equals_h5py_on_every_cell(tmp_path):
    ev = make_events(30_000)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, frames=frames_for(3), capacity_slack=3, **gps_for(ev))
    direct, plain = Ddd17Source(written.path), Ddd17Source(written.path, direct=False)
    assert isinstance(direct._rows, DirectRows) and not isinstance(plain._rows, DirectRows)
    n = direct._h5["dvs/data"].shape[0]
    for col in (0, 1, 2):
        a, b = direct._rows.cells(0, n, col), plain._rows.cells(0, n, col)
        assert len(a) == len(b) == n and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    fast, slow = EventChunk.concatenate(direct.events()), EventChunk.concatenate(plain.events())
    assert_events_equal(fast, slow)
    assert [f.t for f in direct.frames()] == [f.t for f in plain.frames()] == [t for t, _ in written.frames]
    assert direct.counts() == plain.counts()
    assert direct._rows.fallbacks == 0  # the heap was read directly throughout, not through h5py


def test_compressed_rows_are_read_through_h5py(tmp_path):
    path = tmp_path / "rec.hdf5"
    write_rows(path, good_rows(128))
    with h5py.File(path, "r+") as h5:
        rows = h5["dvs/data"][:128]
        del h5["dvs/data"]
        ds = h5.create_dataset("dvs/data", shape=(2048, 3), maxshape=(None, 3), chunks=(128, 3),
                               dtype=h5py.vlen_dtype(np.uint8), compression="gzip")
        ds[:128] = rows
    src = Ddd17Source(path)
    assert not isinstance(src._rows, DirectRows)
    assert len(EventChunk.concatenate(src.events())) == 1280


def test_truncated_file_is_a_one_line_error(tmp_path):
    ev = make_events(20_000)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, **gps_for(ev))
    raw = written.path.read_bytes()
    written.path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(FormatError) as err:
        Ddd17Source(written.path)
    assert str(err.value) == f"{written.path}: not a readable HDF5 file (damaged or truncated)"


def test_a_damaged_heap_collection_costs_only_its_packets(tmp_path):
    ev = make_events(30_000)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, **gps_for(ev))
    with h5py.File(written.path, "r") as h5:
        info = h5["dvs/data"].id.get_chunk_info_by_coord((0, 0))
    with written.path.open("r+b") as fh:
        fh.seek(info.byte_offset)
        elements = np.frombuffer(fh.read(info.size), VLEN_ELEMENT_DTYPE).reshape(-1, 3)
        fh.seek(int(elements[5, 2]["collection"]))
        fh.write(b"XXXX")  # break the GCOL signature of row 5's body collection
    rec, _ = open_converted(tmp_path, written.path)
    with rec:
        counts, n = rec.counts, rec.n_events
    assert counts["dvs_cells_unreadable"] >= 1
    assert counts.get("packets_truncated", 0) + counts.get("packets_bad_header", 0) >= 1
    assert 0.5 * len(written.events) < n < len(written.events)


def test_rotate180_turns_events_and_frames(tmp_path):
    ev = make_events(20_000)
    written = write_ddd17(tmp_path / "rec.hdf5", ev, frames=frames_for(2), **gps_for(ev))
    out = tmp_path / "turned.h5"
    result = CliRunner().invoke(main, ["convert", "ddd17", str(written.path), "-o", str(out), "-q", "--rotate180"])
    assert result.exit_code == 0, result.output
    with Recording(out) as rec:
        back = EventChunk.concatenate(rec.iter_events())
        assert np.array_equal(back.x, 345 - written.events.x) and np.array_equal(back.y, 259 - written.events.y)
        assert np.array_equal(back.t, written.events.t)
        assert np.array_equal(rec.frame(1), written.frames[1][1][::-1, ::-1])
