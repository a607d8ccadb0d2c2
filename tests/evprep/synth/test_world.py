import numpy as np
import pytest

from evprep.synth import render_kernel
from evprep.synth.traverse import Traversal, TraversalSpec, local_to_wgs84, plan_motion
from evprep.synth.world import CONDITIONS, Town, make_route


@pytest.fixture(scope="module")
def town():
    return Town(seed=3, approx_length_m=500)


def test_route_is_a_closed_loop_of_the_asked_length():
    route = make_route(5, 1000)
    assert np.allclose(route.points[0], route.points[-1])
    assert 900 < route.length < 1100
    assert len(route.junction_s) == 12  # the 12 corners of the notched rectangle
    assert np.all(np.diff(route.junction_s) > 0)


def test_the_same_seed_gives_the_same_town(town):
    other = Town(seed=3, approx_length_m=500)
    a = town.render(40.0, -1.8, 0.0, CONDITIONS["day"])
    assert np.array_equal(a, other.render(40.0, -1.8, 0.0, CONDITIONS["day"]))


@pytest.mark.skipif(not render_kernel.HAVE_NUMBA, reason="the compiled renderer needs numba (the `fast` extra)")
@pytest.mark.parametrize("condition", sorted(CONDITIONS))
def test_the_compiled_renderer_gives_numpys_image_bit_for_bit(town, condition):
    """Along a traversal (straights, corners, junctions, lamp pools, both facades, road, sky, fog), with a
    lamp phase, the compiled kernel and the numpy expressions give the same float32 image."""
    cond = CONDITIONS[condition]
    motion = plan_motion(town, TraversalSpec("t", seed=4, distance_m=450, render_hz=20))
    for k in range(0, len(motion.t_us), 25):
        args = (float(motion.s[k]), float(motion.lateral[k]), float(motion.yaw[k]), cond, 0.37 * k, town.camera)
        numpy_image = town._render_numpy(*args)
        assert numpy_image.dtype == np.float32
        assert np.array_equal(town._render_compiled(*args), numpy_image), (condition, k)


def test_places_look_different_from_each_other_and_alike_across_small_offsets(town):
    day = CONDITIONS["day"]
    here = town.render(60.0, -1.8, 0.0, day)
    nearby = town.render(60.5, -1.6, 0.01, day)  # another traversal passing the same place
    elsewhere = town.render(260.0, -1.8, 0.0, day)
    assert np.abs(here - nearby).mean() < 0.5 * np.abs(here - elsewhere).mean()


def test_night_is_dark_and_fog_lowers_contrast(town):
    day = town.render(60.0, -1.8, 0.0, CONDITIONS["day"])
    night = town.render(60.0, -1.8, 0.0, CONDITIONS["night"])
    fog = town.render(60.0, -1.8, 0.0, CONDITIONS["fog"])
    assert np.median(night) < 0.15 * np.median(day)
    assert fog.std() < day.std()


def test_motion_stops_at_junctions_and_covers_the_distance(town):
    spec = TraversalSpec("t", seed=4, distance_m=300, stop_probability=1.0, render_hz=50)
    m = plan_motion(town, spec)
    assert m.s[-1] >= 300 and np.all(np.diff(m.s) >= 0)
    assert (m.speed < 0.01).sum() > 50  # at least one stop of a second or more at 50 Hz
    assert m.speed.max() <= spec.cruise_mps * 1.13
    assert np.all(np.diff(m.t_us) == 20_000)


def test_gps_follows_the_route_with_the_asked_noise(town):
    tr = Traversal(town, TraversalSpec("t", seed=1, distance_m=400, render_hz=50, gps_noise_m=2.0))
    t, lat, lon = tr.gps()
    truth_lat, truth_lon = local_to_wgs84(tr.local_positions(t))
    err_m = np.hypot((lat - truth_lat) * 111_000, (lon - truth_lon) * 85_000)
    assert 0.5 < np.sqrt(np.mean(err_m**2)) < 5.0
    assert np.all(np.diff(t) == 200_000)


@pytest.mark.slow(seconds=4)
def test_events_and_frames_of_a_short_traversal(town):
    """Slow because: it renders and emulates every frame of a 6 m traversal at 100 Hz at the DAVIS346 size (346×260);
    the render tests above check single images, not a traversal's event stream and frame rate."""
    tr = Traversal(town, TraversalSpec("t", seed=2, distance_m=6, render_hz=100))
    chunks = list(tr.events())
    t = np.concatenate([c.t for c in chunks])
    assert len(t) > 10_000 and np.all(np.diff(t) >= 0)
    frames = list(tr.aps_frames())
    assert len(frames) == pytest.approx(tr.duration_s * 20, abs=2)
    assert frames[0][1].dtype == np.uint8 and frames[0][1].shape == (260, 346)


@pytest.mark.slow(seconds=1)
def test_one_pass_gives_the_aps_frames_and_night_is_darker_and_noisier(town):
    """Slow because: it renders and emulates two 8 m traversals (day and night) and the day's frames a second time;
    single images show neither the night's shot noise in events nor that one pass gives the frames of a separate one."""
    day = Traversal(town, TraversalSpec("d", seed=2, start_s_m=60, distance_m=8, start_speed_mps=8, render_hz=100))
    frames: list = []
    day_events = np.concatenate([c.y for c in day.events(frames_out=frames)])
    separate = list(day.aps_frames())
    assert [t for t, _ in frames] == [t for t, _ in separate]
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(frames, separate, strict=True))
    night = Traversal(town, TraversalSpec("n", condition="night", seed=2, start_s_m=60, distance_m=8,
                                          start_speed_mps=8, render_hz=100))
    night_frames: list = []
    night_events = np.concatenate([c.y for c in night.events(frames_out=night_frames)])
    day_img = np.stack([f for _, f in frames]).astype(float)
    night_img = np.stack([f for _, f in night_frames]).astype(float)
    assert night_img.mean() < 0.15 * day_img.mean()
    # grain: frame-to-frame change of a dark frame is mostly sensor noise, relative to its brightness
    grain = lambda img: np.abs(np.diff(img, axis=0)).mean() / img.mean()  # noqa: E731
    assert grain(night_img) > 3 * grain(day_img)
    # the night's shot noise (1 Hz per pixel, 1000× the day's) shows up everywhere, even in the dark sky
    from evprep.synth.traverse import dvs_params_for

    rate = dvs_params_for(CONDITIONS["night"]).shot_noise_rate_hz
    assert rate >= 1000 * dvs_params_for(CONDITIONS["day"]).shot_noise_rate_hz
    sky_rows = 20
    expected_noise = rate * sky_rows * town.camera.width * night.duration_s
    assert (night_events < sky_rows).sum() > 0.5 * expected_noise
    assert len(day_events) > 0
