"""Parameters of the DVS pixel model: v2e's command-line defaults, its presets and the sensor sizes.

The values are facts about v2e (specs/v2e-model.md §1.7–1.8). We copy the **command-line** defaults
(``v2ecore/v2e_args.py``), not the ``EventEmulator`` constructor's, because they are what v2e users get.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal, get_args

from evprep.config_tools import check_fields
from evprep.errors import ConfigError

#: v2e's SHOT_NOISE_INTEN_FACTOR: shot noise at full white is this fraction of the dark rate.
SHOT_NOISE_INTEN_FACTOR = 0.25
#: lin_log switches from linear to log at this DN.
LINLOG_THRESHOLD_DN = 20.0
#: The photoreceptor cutoff scales with (I + 20) / 275 (DN), i.e. the full cutoff at DN 255.
PHOTORECEPTOR_INTENSITY_OFFSET_DN = 20.0
PHOTORECEPTOR_INTENSITY_SCALE_DN = 275.0
#: Thresholds are clamped from below after the mismatch draw.
MIN_THRESHOLD = 0.01

#: v2e's --dvs128/--dvs240/--dvs346/--dvs640/--dvs1024 sizes (width, height).
DVS_SIZES: dict[str, tuple[int, int]] = {
    "dvs128": (128, 128),
    "dvs240": (240, 180),
    "dvs346": (346, 260),
    "dvs640": (640, 480),
    "dvs1024": (1024, 768),
}

Timing = Literal["v2e", "esim"]
TIMING_MODES: tuple[str, ...] = get_args(Timing)


@dataclass(frozen=True)
class DvsParams:
    """The pixel model's parameters; defaults are v2e's CLI defaults.

    Units: thresholds in ln units, rates in Hz, ``refractory_period_s`` in seconds.
    ``timing`` = ``"v2e"`` puts events on v2e's global sub-step grid; ``"esim"`` gives every crossing its own
    linearly interpolated time (not v2e-faithful, more accurate).
    """

    pos_thres: float = 0.2
    neg_thres: float = 0.2
    sigma_thres: float = 0.03
    cutoff_hz: float = 300.0
    leak_rate_hz: float = 0.01
    shot_noise_rate_hz: float = 0.001
    refractory_period_s: float = 0.0005
    leak_jitter_fraction: float = 0.1
    noise_rate_cov_decades: float = 0.1
    photoreceptor_noise: bool = False
    timing: Timing = "v2e"

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("pos_thres", "neg_thres"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number of ln units, got {value}")
        for name in ("sigma_thres", "cutoff_hz", "leak_rate_hz", "shot_noise_rate_hz", "refractory_period_s",
                     "leak_jitter_fraction", "noise_rate_cov_decades"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {value}")
        if self.photoreceptor_noise and not (self.shot_noise_rate_hz > 0 and self.cutoff_hz > 0):
            raise ConfigError(
                "photoreceptor noise needs shot_noise_rate_hz > 0 (its target rate) and cutoff_hz > 0 (its filter)"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_overrides(self, **overrides: Any) -> DvsParams:
        """A copy with some fields replaced (unknown names are a ConfigError)."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"unknown DVS parameters: {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return replace(self, **overrides)


#: v2e's --dvs_params presets (set_dvs_params). Fields not listed keep the CLI values.
PRESETS: dict[str, dict[str, float]] = {
    "clean": {
        "pos_thres": 0.2, "neg_thres": 0.2, "sigma_thres": 0.02, "cutoff_hz": 0.0, "leak_rate_hz": 0.0,
        "shot_noise_rate_hz": 0.0, "refractory_period_s": 0.0, "leak_jitter_fraction": 0.0,
        "noise_rate_cov_decades": 0.0,
    },
    "noisy": {
        "pos_thres": 0.2, "neg_thres": 0.2, "sigma_thres": 0.05, "cutoff_hz": 30.0, "leak_rate_hz": 0.1,
        "shot_noise_rate_hz": 5.0, "refractory_period_s": 0.0, "leak_jitter_fraction": 0.1,
        "noise_rate_cov_decades": 0.1,
    },
}


def default_params() -> DvsParams:
    """v2e's command-line defaults (specs/v2e-model.md §1.8)."""
    return DvsParams()


def params_from_preset(name: str, **overrides: Any) -> DvsParams:
    """The ``clean`` or ``noisy`` preset, optionally with some fields overridden."""
    if name not in PRESETS:
        raise ConfigError(f"unknown DVS preset {name!r}; choose one of {', '.join(PRESETS)}")
    return DvsParams().with_overrides(**PRESETS[name]).with_overrides(**overrides)
