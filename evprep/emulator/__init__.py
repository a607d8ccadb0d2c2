"""A DVS emulator following v2e's pixel model (specs/v2e-model.md), vectorised and streaming.

Library use::

    from evprep.emulator import DvsEmulator, default_params, params_from_preset, emulate

    emu = DvsEmulator(default_params(), width=346, height=260, seed=1)
    for t_us, grey in frames:          # grey: uint8 or float DN, (260, 346)
        chunk = emu.step(grey, t_us)   # EventChunk, absolute µs, p 1 = ON
"""

from evprep.emulator.interpolate import INTERPOLATIONS, InterpolationConfig, Interpolator
from evprep.emulator.params import DVS_SIZES, PRESETS, DvsParams, default_params, params_from_preset
from evprep.emulator.pipeline import Emulation, emulate, prepare_frame
from evprep.emulator.pixel import DvsEmulator, EmulatorStats, inverse_lin_log, lin_log

__all__ = [
    "DVS_SIZES",
    "INTERPOLATIONS",
    "PRESETS",
    "DvsEmulator",
    "DvsParams",
    "Emulation",
    "EmulatorStats",
    "InterpolationConfig",
    "Interpolator",
    "default_params",
    "emulate",
    "inverse_lin_log",
    "lin_log",
    "params_from_preset",
    "prepare_frame",
]
