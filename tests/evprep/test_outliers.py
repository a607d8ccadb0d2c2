"""One bad timestamp must never cost the valid events (issue 15 §1): reproductions with exact counts."""

from __future__ import annotations

import numpy as np
import pytest

from evprep.convert import convert
from evprep.errors import SourceError
from evprep.events import EventChunk, MonotonicGuard, MsIndexBuilder, TimeOutlierFilter
from evprep.recording import Recording
from evprep.sources.mvsec import open_mvsec
from evprep.synth.mvsec_writer import pack_event_array, split_messages, write_mvsec_gt_bag
from tests.evprep.mvsec_fixtures import T0, make_case
from tests.evprep.sources.test_ddd17 import good_rows, open_converted, write_rows
from tests.evprep.sources.test_mvsec import write_raw_event_bag

HOUR = 3600 * 1_000_000


def chunk(t, x=None):
    n = len(t)
    return EventChunk.from_arrays(x if x is not None else np.zeros(n), np.zeros(n), np.asarray(t), np.zeros(n))


def run_filter(parts, **kw):
    filt = TimeOutlierFilter(**kw)
    out = [c for c in filt.stream(chunk(p) for p in parts)]
    return np.concatenate([c.t for c in out]).tolist() if out else [], filt


# -- the filter on hand-made streams ------------------------------------------------------------------
def test_an_isolated_event_ahead_or_behind_is_removed_and_counted():
    t, filt = run_filter([[10, 20, 30 + HOUR, 40, 50, 5, 60]], jump_us=1000, edge_jump_us=10_000)
    assert t == [10, 20, 40, 50, 5, 60]  # 5 is only 45 µs back: the guard's business, not an outlier
    t, filt = run_filter([[10_000, 10_010, 0, 10_020, 10_030]], jump_us=1000, edge_jump_us=5000)
    assert t == [10_000, 10_010, 10_020, 10_030]
    assert filt.counts() == {"events_time_outlier_ahead": 0, "events_time_outlier_behind": 1}


def test_a_run_of_outliers_split_across_chunks_is_removed():
    t, filt = run_filter([[0, 1, 2, 5000], [5001, 5002], [3, 4]], jump_us=1000, edge_jump_us=10_000)
    assert t == [0, 1, 2, 3, 4]
    assert filt.events_time_outlier_ahead == 3


def test_a_real_pause_and_a_clock_reset_are_kept():
    # A pause that does not come back and a jump back that stays back are not outliers.
    t, _ = run_filter([[0, 1, 2, 5000, 5001], [5002, 100, 101, 102]], jump_us=1000, edge_jump_us=10_000,
                      max_run=2)
    assert t == [0, 1, 2, 5000, 5001, 5002, 100, 101, 102]


def test_sparse_real_events_far_apart_are_kept():
    t, filt = run_filter([[0], [2000], [4000], [6000]], jump_us=1000, edge_jump_us=10_000)
    assert t == [0, 2000, 4000, 6000] and filt.counts()["events_time_outlier_ahead"] == 0


def test_outliers_at_the_edges_of_the_stream():
    t, filt = run_filter([[0, 50_000, 50_001, 50_002], [50_003, 50_004 + HOUR]], jump_us=1000,
                         edge_jump_us=10_000)
    assert t == [50_000, 50_001, 50_002, 50_003]
    assert filt.counts() == {"events_time_outlier_ahead": 1, "events_time_outlier_behind": 1}


def test_groups_travel_with_the_events():
    filt = TimeOutlierFilter(jump_us=1000, edge_jump_us=10_000)
    out, ids = filt.apply(chunk([0, 1, 2, 9000, 3, 4]), np.array([0, 0, 1, 1, 2, 2]))
    rest, rest_ids = filt.finish(groups=True)
    assert out.t.tolist() + rest.t.tolist() == [0, 1, 2, 3, 4]
    assert ids.tolist() + rest_ids.tolist() == [0, 0, 1, 2, 2]


def test_ms_index_is_bounded_by_a_real_span():
    builder = MsIndexBuilder(max_span_us=10_000)
    builder.add(np.array([0, 5000], np.int64))
    with pytest.raises(ValueError, match=r"outside 0\.\.10000"):
        builder.add(np.array([10**15], np.int64))


# -- MVSEC bag: one event of one message shifted ----------------------------------------------------
def mvsec_bag_with_outlier(tmp_path, shift_to, message=20, event=7):
    case = make_case(n_events=20_000, seconds=2.0)
    messages = list(split_messages(case.events, 33_333))
    bad = messages[message]
    t = bad.t.copy()
    t[event] = shift_to(int(t[event]))
    messages[message] = EventChunk(bad.x, bad.y, t, bad.p)
    payloads = [pack_event_array(i, int(m.t[-1]), m) for i, m in enumerate(messages)]
    data = write_raw_event_bag(tmp_path / "d.bag", payloads)
    gt = write_mvsec_gt_bag(tmp_path / "g.bag", gps=case.gps)
    return data, gt, case


@pytest.mark.parametrize("name, shift_to, reason", [
    ("plus one hour", lambda t: t + HOUR, "ahead"),
    ("plus one day", lambda t: t + 24 * HOUR, "ahead"),
    ("t = 0", lambda t: 0, "behind"),
    ("year 2106", lambda t: (2**32 - 1) * 1_000_000, "ahead"),
    ("one second back", lambda t: t - 1_500_000, "behind"),
])
def test_mvsec_one_bad_event_costs_only_itself(tmp_path, name, shift_to, reason):
    data, gt, case = mvsec_bag_with_outlier(tmp_path, shift_to)
    src = open_mvsec(data, gt)
    try:
        summary = convert(src, tmp_path / "out.h5", progress=False, source_files=[data, gt], frames=False)
    finally:
        src.close()
    assert summary.events == 20_000 - 1, name
    assert summary.counts[f"events_time_outlier_{reason}"] == 1
    assert summary.counts["events_dropped_backwards"] == 0
    with Recording(tmp_path / "out.h5") as rec:
        assert rec.counts[f"events_time_outlier_{reason}"] == 1
        t0, t1 = rec.time_range()
        assert (t0, t1) == (int(case.events.t[0]), int(case.events.t[-1]))
        assert len(rec.ms_to_idx) == (t1 - t0) // 1000 + 2  # bounded by the real span
        assert rec.n_events == 20_000 - 1


def test_mvsec_outliers_in_the_first_and_last_message(tmp_path):
    case = make_case(n_events=5_000, seconds=2.0)
    messages = list(split_messages(case.events, 33_333))
    first, last = messages[0], messages[-1]
    t0 = first.t.copy()
    t0[0] = 0
    t1 = last.t.copy()
    t1[-1] += 24 * HOUR
    messages[0] = EventChunk(first.x, first.y, t0, first.p)
    messages[-1] = EventChunk(last.x, last.y, t1, last.p)
    data = write_raw_event_bag(tmp_path / "d.bag", [pack_event_array(i, T0, m) for i, m in enumerate(messages)])
    gt = write_mvsec_gt_bag(tmp_path / "g.bag", gps=case.gps)
    src = open_mvsec(data, gt)
    try:
        summary = convert(src, tmp_path / "out.h5", progress=False, frames=False)
    finally:
        src.close()
    assert summary.events == 5_000 - 2
    assert summary.counts["events_time_outlier_behind"] == 1 and summary.counts["events_time_outlier_ahead"] == 1


def test_a_clock_jump_that_lasts_is_a_one_line_error_not_a_memory_error(tmp_path):
    case = make_case(n_events=4_000, seconds=2.0)
    messages = list(split_messages(case.events, 33_333))
    # From message 30 on, every event is three days late: not isolated, so not an outlier.
    shifted = [m if i < 30 else EventChunk(m.x, m.y, m.t + 72 * HOUR, m.p) for i, m in enumerate(messages)]
    data = write_raw_event_bag(tmp_path / "d.bag", [pack_event_array(i, T0, m) for i, m in enumerate(shifted)])
    gt = write_mvsec_gt_bag(tmp_path / "g.bag", gps=case.gps)
    src = open_mvsec(data, gt)
    try:
        with pytest.raises(SourceError, match=r"d.bag: event times jump from .* more than 48 h after"):
            convert(src, tmp_path / "out.h5", progress=False, frames=False, source_files=[data])
    finally:
        src.close()
    assert not (tmp_path / "out.h5").exists() and not list(tmp_path.glob("out.h5.partial*"))


# -- DDD17: one bad device timestamp ---------------------------------------------------------------
@pytest.mark.parametrize("stamp, reason", [(lambda s: s + (1 << 29), "ahead"), (lambda s: -(1 << 31), "behind")])
def test_ddd17_one_bad_device_timestamp_costs_only_its_event(tmp_path, stamp, reason):
    rows = good_rows(4 * 128)
    host, row0, header, body = rows[40]
    words = np.frombuffer(body, "<i4").copy().reshape(-1, 2)
    words[5, 1] = stamp(int(words[5, 1]))
    rows[40] = (host, row0, header, words.tobytes())
    path = tmp_path / "rec.hdf5"
    write_rows(path, rows)
    rec, _ = open_converted(tmp_path, path, frames=False)
    with rec:
        assert rec.n_events == 4 * 128 * 10 - 1
        assert rec.counts[f"events_time_outlier_{reason}"] == 1
        assert rec.counts["events_dropped_backwards"] == 0


def test_guard_after_filter_keeps_everything_valid():
    # The guard alone drops everything up to an outlier; with the filter first, nothing valid is lost.
    stream = [chunk([0, 1, 2 + HOUR, 3]), chunk(list(range(4, 1000)))]
    alone = MonotonicGuard()
    kept_alone = sum(len(alone.apply(c)) for c in stream)
    guard = MonotonicGuard()
    kept = sum(len(guard.apply(c)) for c in TimeOutlierFilter().stream(stream))
    assert kept_alone == 4 and kept == 999
