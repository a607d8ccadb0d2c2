"""The table of damaged inputs: byte damage to every sample file and hand-made semantic damage.

Byte damage (truncation at several offsets, 8 flipped bytes in the header and in the payload, positions
drawn with a fixed seed) may be harmless or fatal, but must never break the contract. Semantic damage
(outliers, NaNs, wrong dtypes, missing fields, wrong topic types, bad options) has a known outcome.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from evprep.events import EventChunk
from tests.adversarial.contract import ERROR, OK, Case, Expect
from tests.adversarial.samples import BRISBANE_EVENTS, DDD17_ROWS, MVSEC_EVENTS, Samples, write_mvsec_bag
from tests.evprep.split.test_cli_split import HAND_FLAGS

SEED = 15
TRUNCATE_AT = (0.0, 0.001, 0.05, 0.3, 0.6, 0.97, 0.9995)
HEADER_FLIPS = 4
PAYLOAD_FLIPS = 5
HOUR = 3_600_000_000

Make = Callable[[Any, Path], tuple[list[str], list[Path]]]


# -- commands, each given the damaged copy of one of its inputs ----------------------------------------------
def copy_inputs(s: Samples, tmp: Path, keys: list[str]) -> dict[str, Path]:
    out = {}
    for key in keys:
        src = s[key]
        dst = tmp / src.name
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy(src, dst)
        out[key] = dst
    return out


def convert_mvsec(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "out.h5"
    return ["convert", "mvsec", str(f["mvsec_data"]), "--gt", str(f["mvsec_gt"]), "-o", str(out), "-q"], [out]


def convert_mvsec_h5(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "out.h5"
    return ["convert", "mvsec", str(f["mvsec_h5_data"]), "--gt", str(f["mvsec_h5_gt"]), "-o", str(out), "-q"], [out]


def convert_ddd17(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "out.h5"
    return ["convert", "ddd17", str(f["ddd17"]), "-o", str(out), "-q"], [out]


def convert_brisbane(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "out.h5"
    return ["convert", "brisbane", "--events", str(f["brisbane_events"]), "--nmea", str(f["brisbane_nmea"]),
            "--gps-offset", "0", "-o", str(out), "-q"], [out]


def convert_dsec(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "out.h5"
    return ["convert", "h5", str(f["dsec"]), "--poses", str(f["dsec_poses"]), "-o", str(out), "-q"], [out]


def convert_robotcar(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "out.h5"
    return ["convert", "robotcar", str(f["robotcar"]), "-o", str(out), "--width", "64", "--height", "48",
            "--dvs-params", "clean", "-q"], [out]


def info_recording(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    return ["info", str(f["recording"])], []


def split_recordings(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "shards"
    return ["split", str(f["rec_a"]), str(f["rec_b"]), "-o", str(out), *HAND_FLAGS], [out]


def stats_shards(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    return ["stats", str(f["shards"])], []


def export_shards(f: dict[str, Path], tmp: Path) -> tuple[list[str], list[Path]]:
    out = tmp / "vg"
    return ["export", "vg", str(f["shards"]), "-o", str(out), "-q"], [out]


#: (input key, the file inside it to damage or None for the input itself, the inputs the command needs, command)
TARGETS: list[tuple[str, str | None, list[str], Callable[[dict[str, Path], Path], tuple[list[str], list[Path]]]]] = [
    ("mvsec_data", None, ["mvsec_data", "mvsec_gt"], convert_mvsec),
    ("mvsec_gt", None, ["mvsec_data", "mvsec_gt"], convert_mvsec),
    ("mvsec_h5_data", None, ["mvsec_h5_data", "mvsec_h5_gt"], convert_mvsec_h5),
    ("mvsec_h5_gt", None, ["mvsec_h5_data", "mvsec_h5_gt"], convert_mvsec_h5),
    ("ddd17", None, ["ddd17"], convert_ddd17),
    ("brisbane_events", None, ["brisbane_events", "brisbane_nmea"], convert_brisbane),
    ("brisbane_nmea", None, ["brisbane_events", "brisbane_nmea"], convert_brisbane),
    ("dsec", None, ["dsec", "dsec_poses"], convert_dsec),
    ("dsec_poses", None, ["dsec", "dsec_poses"], convert_dsec),
    ("robotcar", "stereo/centre/*.png", ["robotcar"], convert_robotcar),
    ("robotcar", "gps/ins.csv", ["robotcar"], convert_robotcar),
    ("robotcar", "stereo.timestamps", ["robotcar"], convert_robotcar),
    ("recording", None, ["recording"], info_recording),
    ("rec_a", None, ["rec_a", "rec_b"], split_recordings),
    ("shards", "manifest.json", ["shards"], stats_shards),
    ("shards", "train/shard-00000.h5", ["shards"], stats_shards),
    ("shards", "test/shard-00000.h5", ["shards"], export_shards),
]


def _target_file(root: Path, inner: str | None) -> Path:
    if inner is None:
        return root
    return sorted(root.glob(inner))[0] if "*" in inner else root / inner


def truncate(path: Path, fraction: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def flip(path: Path, offset: int, n: int = 8) -> None:
    data = bytearray(path.read_bytes())
    for i in range(offset, min(offset + n, len(data))):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def flip_at(path: Path, header: int | None, fraction: float | None) -> None:
    size = path.stat().st_size
    offset = min(header, max(size - 1, 0)) if header is not None else int(size * float(fraction or 0))
    flip(path, offset)


def byte_cases() -> list[Case]:
    """Truncations and flips of every target: header flips in the first 512 bytes, payload flips at
    seeded fractions of the file (past its first 10 %)."""
    rng = np.random.default_rng(SEED)
    cases: list[Case] = []
    for key, inner, needs, command in TARGETS:
        name = f"{key}:{inner or 'file'}"
        damages: list[tuple[str, str, Callable[[Path], None]]] = []
        for fraction in TRUNCATE_AT:
            damages.append(("truncation", f"cut at {fraction:g}", lambda p, f=fraction: truncate(p, f)))
        for off in rng.integers(0, 512, HEADER_FLIPS).tolist():
            damages.append(("flip", f"header byte {off}", lambda p, o=off: flip_at(p, o, None)))
        for frac in rng.uniform(0.1, 1.0, PAYLOAD_FLIPS).round(4).tolist():
            damages.append(("flip", f"payload at {frac:g}", lambda p, f=frac: flip_at(p, None, f)))
        for kind, label, damage in damages:
            def make(s: Samples, tmp: Path, key=key, inner=inner, needs=needs, command=command,
                     damage=damage) -> tuple[list[str], list[Path]]:
                files = copy_inputs(s, tmp, needs)
                damage(_target_file(files[key], inner))
                return command(files, tmp)
            cases.append(Case(f"{name} {label}", kind, make))
    return cases


def all_cases() -> list[Case]:
    return byte_cases() + semantic_cases()


# -- semantic damage -------------------------------------------------------------------------------------------
def mvsec_with(edit: Callable[[list[EventChunk]], list[EventChunk]]) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        files = copy_inputs(s, tmp, ["mvsec_gt"])
        files["mvsec_data"] = write_mvsec_bag(tmp / "seq_data.bag", edit(list(s.mvsec_messages)))
        return convert_mvsec(files, tmp)
    return make


def shift_event(message: int, event: int, to: Callable[[int], int]) -> Callable[[list[EventChunk]], list[EventChunk]]:
    def edit(msgs: list[EventChunk]) -> list[EventChunk]:
        m = msgs[message]
        t = m.t.copy()
        t[event] = to(int(t[event]))
        msgs[message] = EventChunk(m.x, m.y, t, m.p)
        return msgs
    return edit


def move_x(message: int, event: int, x: int) -> Callable[[list[EventChunk]], list[EventChunk]]:
    def edit(msgs: list[EventChunk]) -> list[EventChunk]:
        m = msgs[message]
        xs = m.x.copy()
        xs[event] = x
        msgs[message] = EventChunk(xs, m.y, m.t, m.p)
        return msgs
    return edit


def h5_edit(key: str, command: Callable[..., tuple[list[str], list[Path]]], needs: list[str],
            edit: Callable[[h5py.File], None]) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        files = copy_inputs(s, tmp, needs)
        with h5py.File(files[key], "r+") as h5:
            edit(h5)
        return command(files, tmp)
    return make


def replace_dataset(name: str, data: Callable[[np.ndarray], np.ndarray]) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        old = h5[name][()]
        del h5[name]
        new = data(old)
        h5.create_dataset(name, data=new, dtype=h5py.string_dtype() if new.dtype == object else None)
    return edit


def set_values(name: str, index: Any, value: Any) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        block = h5[name][()]
        block[index] = value
        h5[name][...] = block
    return edit


def delete(name: str) -> Callable[[h5py.File], None]:
    def edit(h5: h5py.File) -> None:
        del h5[name]
    return edit


def text_edit(key: str, command: Callable[..., tuple[list[str], list[Path]]], needs: list[str],
              edit: Callable[[bytes], bytes], inner: str | None = None) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        files = copy_inputs(s, tmp, needs)
        path = _target_file(files[key], inner)
        path.write_bytes(edit(path.read_bytes()))
        return command(files, tmp)
    return make


def parquet_with(columns: Callable[[Samples], dict[str, np.ndarray]]) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = copy_inputs(s, tmp, ["brisbane_nmea"])
        files["brisbane_events"] = tmp / "traverse.parquet"
        pq.write_table(pa.table(columns(s)), files["brisbane_events"])
        return convert_brisbane(files, tmp)
    return make


def brisbane_columns(t_nan: tuple[int, ...] = (), x_bad: dict[int, float] | None = None,
                     drop: str | None = None, x_text: bool = False) -> Callable[[Samples], dict[str, np.ndarray]]:
    def cols(s: Samples) -> dict[str, np.ndarray]:
        ev = s.brisbane
        t = ev.t.astype(np.float64)
        x = ev.x.astype(np.float64)
        t[list(t_nan)] = np.nan
        for i, v in (x_bad or {}).items():
            x[i] = v
        out = {"t": t, "x": x.astype(str) if x_text else x, "y": ev.y.astype(np.float64), "p": ev.p}
        if drop:
            del out[drop]
        return out
    return cols


def gt_with_wrong_gps_type(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
    from rosbags.rosbag1 import Writer

    from evprep.sources.rosmsgs import POSE_STAMPED, typestore
    from evprep.synth.mvsec_writer import pose_message

    files = copy_inputs(s, tmp, ["mvsec_data"])
    gt = tmp / "seq_gt.bag"
    with Writer(gt) as w:
        conn = w.add_connection("/gps/fix", POSE_STAMPED, typestore=typestore())
        t0 = int(s.mvsec_messages[0].t[0])
        for i in range(5):
            w.write(conn, (t0 + i * 100_000) * 1000, pose_message(i, t0 + i * 100_000, i, 0, 0))
    files["mvsec_gt"] = gt
    return convert_mvsec(files, tmp)


def events_topic_with_wrong_type(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
    from rosbags.rosbag1 import Writer

    from evprep.sources.rosmsgs import IMAGE, typestore
    from evprep.synth.mvsec_writer import image_message

    files = copy_inputs(s, tmp, ["mvsec_gt"])
    data = tmp / "seq_data.bag"
    with Writer(data) as w:
        conn = w.add_connection("/davis/left/events", IMAGE, typestore=typestore())
        t0 = int(s.mvsec_messages[0].t[0])
        w.write(conn, t0 * 1000, image_message(0, t0, np.zeros((4, 4), np.uint8)))
    files["mvsec_data"] = data
    return convert_mvsec(files, tmp)


def ddd17_bad_stamp(stamp: Callable[[int], int]) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        from tests.evprep.sources.test_ddd17 import good_rows, write_rows

        rows = good_rows(DDD17_ROWS)
        host, row0, header, body = rows[40]
        words = np.frombuffer(body, "<i4").copy().reshape(-1, 2)
        words[5, 1] = stamp(int(words[5, 1]))
        rows[40] = (host, row0, header, words.tobytes())
        path = tmp / "rec1487350455.hdf5"
        write_rows(path, rows)
        return convert_ddd17({"ddd17": path}, tmp)
    return make


def option_case(argv_tail: list[str], command: Callable[..., tuple[list[str], list[Path]]],
                needs: list[str]) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        argv, outputs = command(copy_inputs(s, tmp, needs), tmp)
        return argv + argv_tail, outputs
    return make


def split_config(text: bytes) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        cfg = tmp / "split.toml"
        cfg.write_bytes(text)
        argv, outputs = split_recordings(copy_inputs(s, tmp, ["rec_a", "rec_b"]), tmp)
        return [*argv, "--config", str(cfg)], outputs
    return make


def manifest_edit(edit: Callable[[dict[str, Any]], None]) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        import json

        files = copy_inputs(s, tmp, ["shards"])
        path = files["shards"] / "manifest.json"
        manifest = json.loads(path.read_text())
        edit(manifest)
        path.write_text(json.dumps(manifest))
        return stats_shards(files, tmp)
    return make


def emulate_folder(rate: str) -> Make:
    def make(s: Samples, tmp: Path) -> tuple[list[str], list[Path]]:
        files = copy_inputs(s, tmp, ["robotcar"])
        out = tmp / "ev.h5"
        frames = files["robotcar"] / "stereo" / "centre"
        return ["emulate", str(frames), "-o", str(out), "--frame-rate", rate, "-q"], [out]
    return make


def semantic_cases() -> list[Case]:
    n = MVSEC_EVENTS
    ok = OK
    c = [
        # outlier values: every valid event kept
        Case("mvsec one event +1 h", "value", mvsec_with(shift_event(20, 7, lambda t: t + HOUR)),
             Expect(ok, n - 1, {"events_time_outlier_ahead": 1, "events_dropped_backwards": 0})),
        Case("mvsec one event +1 day", "value", mvsec_with(shift_event(20, 7, lambda t: t + 24 * HOUR)),
             Expect(ok, n - 1, {"events_time_outlier_ahead": 1})),
        Case("mvsec one event at t = 0", "value", mvsec_with(shift_event(30, 0, lambda t: 0)),
             Expect(ok, n - 1, {"events_time_outlier_behind": 1})),
        Case("mvsec one event in 2106", "value", mvsec_with(shift_event(10, 3, lambda t: (2**32 - 1) * 10**6)),
             Expect(ok, n - 1, {"events_time_outlier_ahead": 1})),
        Case("mvsec first event at t = 0", "value", mvsec_with(shift_event(0, 0, lambda t: 0)),
             Expect(ok, n - 1, {"events_time_outlier_behind": 1})),
        Case("mvsec last event +1 day", "value", mvsec_with(shift_event(-1, -1, lambda t: t + 24 * HOUR)),
             Expect(ok, n - 1, {"events_time_outlier_ahead": 1})),
        Case("mvsec x outside the sensor", "value", mvsec_with(move_x(5, 2, 4000)),
             Expect(ok, n - 1, {"events_out_of_bounds": 1})),
        Case("mvsec all later messages +3 days", "value",
             mvsec_with(lambda m: m[:30] + [EventChunk(c.x, c.y, c.t + 72 * HOUR, c.p) for c in m[30:]]),
             Expect(ERROR, message="more than 48 h after the first event")),
        Case("mvsec gt /gps/fix of type PoseStamped", "topic", gt_with_wrong_gps_type,
             Expect(ERROR, message="topic /gps/fix has type geometry_msgs/PoseStamped")),
        Case("mvsec events topic of type Image", "topic", events_topic_with_wrong_type,
             Expect(ERROR, message="topic /davis/left/events has type sensor_msgs/Image")),
        Case("mvsec hdf5 NaN time and negative x", "value",
             h5_edit("mvsec_h5_data", convert_mvsec_h5, ["mvsec_h5_data", "mvsec_h5_gt"],
                     lambda h5: (set_values("davis/left/events", (100, 2), np.nan)(h5),
                                 set_values("davis/left/events", (200, 0), -3.0)(h5))),
             Expect(ok, n - 2, {"events_time_invalid": 1, "events_out_of_bounds": 1})),
        Case("mvsec hdf5 events as strings", "dtype",
             h5_edit("mvsec_h5_data", convert_mvsec_h5, ["mvsec_h5_data", "mvsec_h5_gt"],
                     replace_dataset("davis/left/events", lambda a: a.astype("S8"))), Expect(ERROR)),
        Case("mvsec hdf5 gt without poses", "missing",
             h5_edit("mvsec_h5_gt", convert_mvsec_h5, ["mvsec_h5_data", "mvsec_h5_gt"], delete("davis/left/pose")),
             Expect(ERROR, message="davis/left/pose")),
        Case("ddd17 one device stamp ahead", "value", ddd17_bad_stamp(lambda v: v + (1 << 29)),
             Expect(ok, DDD17_ROWS * 10 - 1, {"events_time_outlier_ahead": 1, "events_dropped_backwards": 0})),
        Case("ddd17 one device stamp far back", "value", ddd17_bad_stamp(lambda v: -(1 << 31)),
             Expect(ok, DDD17_ROWS * 10 - 1, {"events_time_outlier_behind": 1})),
        Case("ddd17 without dvs", "missing", h5_edit("ddd17", convert_ddd17, ["ddd17"], delete("dvs")),
             Expect(ERROR)),
        Case("ddd17 without latitude", "missing", h5_edit("ddd17", convert_ddd17, ["ddd17"], delete("latitude")),
             Expect(ERROR)),
        Case("brisbane NaN times, bad x", "value",
             parquet_with(brisbane_columns(t_nan=(10, 500), x_bad={20: -1.0, 21: 346.0, 22: np.nan})),
             Expect(ok, BRISBANE_EVENTS - 5, {"events_time_invalid": 2, "events_out_of_bounds": 3})),
        Case("brisbane without p", "missing", parquet_with(brisbane_columns(drop="p")),
             Expect(ERROR, message="missing column p")),
        Case("brisbane x as text", "dtype", parquet_with(brisbane_columns(x_text=True)),
             Expect(ERROR, message="column x has type string")),
        Case("brisbane nmea not ascii", "encoding",
             text_edit("brisbane_nmea", convert_brisbane, ["brisbane_events", "brisbane_nmea"],
                       lambda b: b"\xff\xfe" * 50 + b), Expect()),
        Case("dsec float x with NaN and -1", "value",
             h5_edit("dsec", convert_dsec, ["dsec", "dsec_poses"], replace_dataset(
                 "events/x", lambda a: np.where(np.arange(len(a)) == 5, np.nan,
                                                np.where(np.arange(len(a)) == 6, -1.0, a.astype(np.float32))))),
             Expect(ok, 4000 - 2, {"events_out_of_bounds": 2})),
        Case("dsec t as strings", "dtype",
             h5_edit("dsec", convert_dsec, ["dsec", "dsec_poses"],
                     replace_dataset("events/t", lambda a: a.astype("S12"))),
             Expect(ERROR)),
        Case("dsec without events/p", "missing", h5_edit("dsec", convert_dsec, ["dsec", "dsec_poses"],
                                                         delete("events/p")), Expect(ERROR)),
        Case("pose csv NaN row", "value", text_edit("dsec_poses", convert_dsec, ["dsec", "dsec_poses"],
                                                    lambda b: b.replace(b"\n", b"\n0,nan,nan\n", 1)),
             Expect(ok, 4000, {"poses_invalid": 1})),
        Case("pose csv not UTF-8", "encoding", text_edit("dsec_poses", convert_dsec, ["dsec", "dsec_poses"],
                                                         lambda b: b + b"\xff\xfe\n"),
             Expect(ERROR, message="not UTF-8 text")),
        Case("pose csv without northing", "missing",
             text_edit("dsec_poses", convert_dsec, ["dsec", "dsec_poses"], lambda b: b.replace(b"northing", b"n")),
             Expect(ERROR, message="pose CSV header")),
        Case("recording events/t as float", "dtype",
             h5_edit("rec_a", split_recordings, ["rec_a", "rec_b"], replace_dataset("events/t", lambda a: a * 1.0)),
             Expect(ERROR, message="events/t: has dtype float64")),
        Case("recording without ms_to_idx", "missing",
             h5_edit("recording", info_recording, ["recording"], delete("ms_to_idx")),
             Expect(ERROR, message="missing datasets ms_to_idx")),
        Case("manifest shard path ..", "path", manifest_edit(lambda m: m["shards"][0].update(path="../../x.h5")),
             Expect(ERROR, message="leaves the shard directory")),
        Case("manifest bins as text", "dtype", manifest_edit(lambda m: m["shards"][0].update(bins="3")),
             Expect(ERROR, message="bins must be an integer")),
        Case("manifest without shards", "missing", manifest_edit(lambda m: m.pop("shards")),
             Expect(ERROR, message="manifest has no 'shards'")),
        Case("manifest NaN threshold", "value", manifest_edit(lambda m: m["thresholds"].update(phi_m=float("nan"))),
             Expect(ERROR, message="thresholds.phi_m")),
        Case("split TOML not UTF-8", "encoding", split_config(b"cell_m = 100\n# \xff\xfe\n"),
             Expect(ERROR, message="not UTF-8")),
        Case("split TOML min_speed_mps = nan", "value", split_config(b"min_speed_mps = nan\n"),
             Expect(ERROR, message="min_speed_mps: must be a finite number")),
        Case("split TOML shard_mb = inf", "value", split_config(b"shard_mb = inf\n"),
             Expect(ERROR, message="shard_mb: must be a finite number")),
        Case("split TOML shard_bins = -5", "value", split_config(b"shard_bins = -5\n"),
             Expect(ERROR, message="shard_bins and shard_mb must be positive")),
    ]
    for flag, value, message in (("--cell", "nan", "--cell: 'nan' is not a finite number"),
                                 ("--test-fraction", "inf", "--test-fraction: 'inf' is not a finite number"),
                                 ("--test-fraction", "1e300", "test_fraction must be more than 0 and at most 1"),
                                 ("--seed", "-1", "seed must be 0 or more, got -1"),
                                 ("--lambda", "-3", "lambda_m must be positive, got -3.0"),
                                 ("--min-events", "1e3", "--min-events: '1e3' is not an integer"),
                                 ("--shard-mb", "0", "shard_bins and shard_mb must be positive")):
        c.append(Case(f"split {flag} {value}", "option",
                      option_case([flag, value], split_recordings, ["rec_a", "rec_b"]),
                      Expect(ERROR, message=message)))
    c.append(Case("split --cell 1e300", "option", option_case(["--cell", "1e300"], split_recordings,
                                                              ["rec_a", "rec_b"])))
    for flag, value in (("--gps-offset", "nan"), ("--gps-offset", "1e300")):
        c.append(Case(f"convert brisbane {flag} {value}", "option",
                      option_case([flag, value], convert_brisbane, ["brisbane_events", "brisbane_nmea"]),
                      Expect(ERROR, message=flag)))
    c.append(Case("convert h5 --time-offset 1e300", "option",
                  option_case(["--time-offset", "1e300"], convert_dsec, ["dsec", "dsec_poses"]),
                  Expect(ERROR, message="--time-offset")))
    for rate in ("nan", "inf", "-inf"):
        c.append(Case(f"emulate --frame-rate {rate}", "option", emulate_folder(rate),
                      Expect(ERROR, message="--frame-rate")))
    return c
