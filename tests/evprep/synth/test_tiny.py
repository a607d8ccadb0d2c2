"""The learning world of evprep.synth.tiny: roles by condition, and a night that really differs from the day."""

from __future__ import annotations

import numpy as np

from evprep.recording import open_recording
from evprep.shards import ShardSet
from evprep.synth.tiny import DAY, LEARNING_ROUTE, NIGHT, make_learning_dataset, stripe_world, write_traversal


def _events(path):
    with open_recording(path) as rec:
        return rec.events_at(0, rec.n_events)


def _on_share(events, cells: int = 100 * LEARNING_ROUTE.sensor_size[0]) -> np.ndarray:
    """Share of ON events in each 50 ms × column cell of the first 5 s (NaN where there are none)."""
    cell = ((events.t - events.t[0]) // 50_000) * LEARNING_ROUTE.sensor_size[0] + events.x
    n = np.bincount(cell, minlength=cells)
    on = np.bincount(cell, weights=events.p, minlength=cells)
    with np.errstate(invalid="ignore"):
        return on / n


def test_learning_dataset_has_day_database_and_night_queries(tmp_path):
    shards = ShardSet(make_learning_dataset(tmp_path, laps=1.0), verify=False)
    bins = shards.bins
    by_role = bins.groupby("role")["recording"].unique()
    assert sorted(by_role[0]) == ["day0"] and sorted(by_role[1]) == ["night1"]  # database 0, queries 1
    assert set(bins["split"]) == {"train", "test"}
    assert bins.loc[bins["role"] == 1, "has_positive"].mean() > 0.9


def test_night_inverts_polarity_and_lights_the_lower_half(tmp_path):
    """Same seed and traversal index: the same drive and the same stripes, seen by day and by night."""
    day, night = (_events(write_traversal(tmp_path / f"{c.name}.h5", LEARNING_ROUTE, seed=3, traversal=0,
                                          laps=0.1, frames=False, condition=c)) for c in (DAY, NIGHT))
    _, top, bottom, _ = stripe_world(LEARNING_ROUTE, 3)
    assert night.y.mean() > day.y.mean() + 0.1 * (bottom - top).mean()  # lower halves (rows grow downwards)
    # where a stripe is (50 ms × column cells with events in both), the night's polarity is the day's inverted
    day_on, night_on = _on_share(day), _on_share(night)
    both = np.isfinite(day_on) & np.isfinite(night_on)
    assert both.sum() > 500
    assert np.corrcoef(day_on[both], night_on[both])[0, 1] < -0.8
