import numpy as np
import pytest

from evprep.errors import EvprepError
from evprep.geo import (
    PoseTrack,
    choose_utm_crs,
    interpolate_positions,
    path_length,
    project_wgs84,
    sort_unique_times,
    track_from_wgs84,
    unproject_to_wgs84,
    utm_epsg,
)


@pytest.mark.parametrize(
    ("lat", "lon", "epsg", "easting", "northing"),
    [
        (51.752, -1.258, "EPSG:32630", 620_265, 5_734_892),  # Oxford (RobotCar), zone 30U
        (39.952, -75.193, "EPSG:32618", 483_497, 4_422_470),  # West Philadelphia (MVSEC), 18S
        (47.377, 8.542, "EPSG:32632", 465_403, 5_247_151),  # Zurich (DDD17), 32T
    ],
)
def test_utm_known_points(lat, lon, epsg, easting, northing):
    # The reference table (specs/formats.md §6) rounds lat/lon to 3 decimals (up to ~50 m), hence the tolerance.
    assert utm_epsg(lat, lon) == epsg
    e, n = project_wgs84(np.array([lat]), np.array([lon]), epsg)
    assert abs(e[0] - easting) < 60 and abs(n[0] - northing) < 60
    back_lat, back_lon = unproject_to_wgs84(e, n, epsg)
    assert back_lat[0] == pytest.approx(lat, abs=1e-9) and back_lon[0] == pytest.approx(lon, abs=1e-9)


def test_utm_on_the_central_meridian_is_exact():
    # On the central meridian easting is the false easting and northing is k0 times the meridian arc
    # (WGS84 arc from the equator to 45° = 4 984 944.378 m).
    e, n = project_wgs84(np.array([0.0, 45.0]), np.array([-75.0, -75.0]), "EPSG:32618")
    assert e == pytest.approx([500_000.0, 500_000.0], abs=1e-6)
    assert n[0] == pytest.approx(0.0, abs=1e-6) and n[1] == pytest.approx(0.9996 * 4_984_944.378, abs=0.01)


def test_southern_hemisphere_uses_327():
    assert utm_epsg(-27.47, 153.02) == "EPSG:32756"  # Brisbane


def test_zone_of_a_drive_across_a_zone_edge_is_the_median_fixes_zone():
    lon = np.array([11.9, 11.95, 12.01, 12.02, 12.03])  # 32/33 edge at 12°E; most fixes east of it
    assert choose_utm_crs(np.full(5, 48.0), lon) == "EPSG:32633"
    with pytest.raises(EvprepError, match="no position fixes"):
        choose_utm_crs(np.array([]), np.array([]))


def test_track_from_wgs84_stores_both_coordinate_pairs():
    tr = track_from_wgs84(np.array([0, 1]), np.array([51.752, 51.753]), np.array([-1.258, -1.258]))
    assert tr.crs == "EPSG:32630"
    assert path_length(tr) == pytest.approx(111.25, abs=0.5)  # 0.001° of latitude


def local(t, e, n):
    return PoseTrack(t=np.array(t, np.int64), easting=np.array(e, float), northing=np.array(n, float))


def test_interpolation_is_linear_and_refuses_gaps_and_the_outside():
    tr = local([0, 10, 20, 100], [0, 10, 20, 100], [0, 0, 0, 0])
    e, _, valid = interpolate_positions(tr, np.array([5, 15, 50, -1, 101, 20]), max_gap_us=30)
    assert valid.tolist() == [True, True, False, False, False, True]
    assert e[0] == 5 and e[1] == 15 and e[5] == 20 and np.isnan(e[2])


def test_sort_unique_times_keeps_the_first_of_equal_times():
    tr, dropped = sort_unique_times(local([3, 1, 1, 2], [30, 10, 11, 20], [0, 0, 0, 0]))
    assert tr.t.tolist() == [1, 2, 3] and tr.easting.tolist() == [10, 20, 30] and dropped == 1
