"""The shared configuration machinery: configs that cannot be invalid, one size parser, one TOML loader."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from evprep.config_tools import choices_of, parse_size
from evprep.emulator.interpolate import InterpolationConfig
from evprep.emulator.params import DvsParams
from evprep.errors import ConfigError
from evprep.split.config import FIELD_NAMES, SplitConfig, build_config


@pytest.mark.parametrize(("text", "size"), [("346x260", (346, 260)), (" 64X48 ", (64, 48)), ("1x1", (1, 1))])
def test_size_parser_reads_width_then_height(text: str, size: tuple[int, int]) -> None:
    assert parse_size(text) == size


@pytest.mark.parametrize("text", ["0x5", "5x0", "64by48", "64x", "x48", "-1x5", "64x48x2", "1.5x2", ""])
def test_size_parser_refuses_anything_else(text: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_size(text, where="--sensor-size")
    assert str(err.value) == ("--sensor-size: expected WIDTHxHEIGHT with positive integers, such as 346x260, "
                              f"got {text!r}")


@pytest.mark.parametrize(("values", "message"), [
    ({"cell_m": math.nan}, "cell_m: must be a finite number, got nan"),
    ({"cell_m": math.inf}, "cell_m: must be a finite number, got inf"),
    ({"max_gps_gap_s": -math.inf}, "max_gps_gap_s: must be a finite number, got -inf"),
    ({"lambda_m": math.nan}, "lambda_m: must be a finite number, got nan"),
    ({"buffer_m": math.inf}, "buffer_m: must be a finite number, got inf"),
    ({"min_events": -1}, "min_events must be 0 or more, got -1"),
    ({"seed": -1}, "seed must be 0 or more, got -1"),
    ({"random_negatives": -3}, "random_negatives and hard_negatives must be at least 1"),
    ({"shard_bins": 0}, "shard_bins and shard_mb must be positive"),
    ({"min_events": 2.5}, "min_events: expected an integer, got 2.5"),
    ({"frames": 1}, "frames: expected true or false, got 1"),
    ({"window": None}, "window: must not be empty"),
])
def test_an_invalid_split_config_cannot_be_built(values: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        SplitConfig(**values)
    assert str(err.value) == message
    with pytest.raises(ConfigError):
        dataclasses.replace(SplitConfig(), **values)


def test_numbers_are_normalised_so_equal_configs_hash_equal() -> None:
    direct = SplitConfig(cell_m=30, lambda_m=10)
    assert isinstance(direct.cell_m, float) and direct.cell_m == 30.0
    assert direct.hash() == build_config(cell_m=30.0, lambda_m=10.0).hash()
    assert SplitConfig().hash() == build_config().hash()


def test_unknown_toml_key_lists_the_valid_keys(tmp_path: Path) -> None:
    toml = tmp_path / "split.toml"
    toml.write_text("cell_m = 30\nwindw = 'time:10ms'\n")
    with pytest.raises(ConfigError) as err:
        build_config(toml)
    assert str(err.value) == f"{toml}: top level: unknown key 'windw'; known keys: {', '.join(FIELD_NAMES)}"
    assert "window, stride, min_events" in str(err.value)


def test_a_bad_value_names_the_file_it_came_from(tmp_path: Path) -> None:
    toml = tmp_path / "split.toml"
    toml.write_text("[split]\ncell_m = nan\n")
    with pytest.raises(ConfigError) as err:
        build_config(toml)
    assert str(err.value) == f"{toml}: cell_m: must be a finite number, got nan"
    with pytest.raises(ConfigError) as err:
        build_config(toml, cell_m=-1.0)  # the flag wins; its value is not the file's
    assert str(err.value) == "cell_m must be positive, got -1.0"
    with pytest.raises(ConfigError, match=r"nope\.toml: no such configuration file"):
        build_config(tmp_path / "nope.toml")


def test_emulator_configs_refuse_non_finite_and_out_of_range_values() -> None:
    with pytest.raises(ConfigError, match=r"^cutoff_hz: must be a finite number, got inf$"):
        DvsParams(cutoff_hz=math.inf)
    with pytest.raises(ConfigError, match=r"^pos_thres: must be a finite number, got nan$"):
        DvsParams(pos_thres=math.nan)
    with pytest.raises(ConfigError, match=r"^timing: expected one of v2e, esim, got 'exact'$"):
        DvsParams(timing="exact")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"^upsampling: must be 1 or more, got 0$"):
        InterpolationConfig(upsampling=0)
    with pytest.raises(ConfigError, match=r"^timestamp_resolution_us: must be positive, got -5$"):
        InterpolationConfig(timestamp_resolution_us=-5)
    assert choices_of(InterpolationConfig, "mode") == ("none", "linear", "flow")
    assert DvsParams(cutoff_hz=300).cutoff_hz == 300.0 and isinstance(DvsParams(cutoff_hz=300).cutoff_hz, float)
