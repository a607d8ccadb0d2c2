"""Every source is a context manager: ``with`` closes its files, also when the block raises."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evprep.events import EventChunk
from evprep.sources.base import Source, SourceBase
from evprep.sources.brisbane import BrisbaneSource
from evprep.sources.ddd17 import Ddd17Source
from evprep.sources.h5events import H5EventsSource
from evprep.sources.mvsec import MvsecBagSource, MvsecHdf5Source
from evprep.sources.robotcar import RobotcarSource
from evprep.synth.h5_writer import write_dsec_events


@pytest.mark.parametrize("cls", [BrisbaneSource, Ddd17Source, H5EventsSource, MvsecBagSource, MvsecHdf5Source,
                                 RobotcarSource])
def test_every_source_class_is_a_context_manager(cls: type) -> None:
    assert issubclass(cls, SourceBase) and callable(cls.close)


def test_with_closes_the_source_when_the_block_raises(tmp_path: Path) -> None:
    chunk = EventChunk.from_arrays(np.arange(10) % 8, np.arange(10) % 6, np.arange(10) * 100, np.arange(10) % 2)
    path = write_dsec_events(tmp_path / "events.h5", chunk)

    class Stop(Exception):
        pass

    with pytest.raises(Stop), H5EventsSource(path, sensor_size=(8, 6)) as source:
        assert isinstance(source, Source) and source._h5  # open inside the block
        raise Stop
    assert not source._h5  # an h5py file is falsy once closed
    with H5EventsSource(path, sensor_size=(8, 6)) as source:
        assert sum(len(c) for c in source.events()) == 10
    assert not source._h5
