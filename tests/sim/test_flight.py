import numpy as np
import pytest

from sim import city as C
from sim import flight as F


def test_flight_follows_contract(medium_city):
    fl = F.sequence(medium_city, 3, T=8, sub=8)
    assert fl.n_frames == 64 and fl.frame_poses.shape == (64, 4, 4) and fl.drone_poses.shape == (64, 3)
    np.testing.assert_array_equal(fl.moment_frames, np.arange(8) * 8 + 7)
    assert 10.0 <= fl.altitude <= 30.0 and np.deg2rad(20) <= fl.pitch <= np.deg2rad(40)
    # camera at the drone, looking along the heading, pitched down
    for f in (0, 30, 63):
        T = fl.frame_poses[f]
        x, y, yaw = fl.drone_poses[f]
        np.testing.assert_allclose(T[:3, 3], [x, y, fl.altitude], atol=1e-9)
        z = T[:3, 2]
        assert z[2] == pytest.approx(-np.sin(fl.pitch))
        assert np.arctan2(z[1], z[0]) == pytest.approx(yaw, abs=1e-9)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    step = np.linalg.norm(np.diff(fl.drone_poses[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, F.OUTDOOR_SPEED / F.FPS, rtol=0.05)


@pytest.mark.parametrize("seed", range(6))
def test_flights_stay_in_free_space(medium_city, seed):
    fl = F.sequence(medium_city, seed)
    assert F.is_free(medium_city, fl, clearance=2.0, v_margin=2.0)
    W, H = medium_city.size_m
    assert np.all((fl.drone_poses[:, :2] > 55) & (fl.drone_poses[:, :2] < np.array([W, H]) - 55))


def test_flight_is_deterministic(medium_city):
    a, b = F.sequence(medium_city, 9), F.sequence(medium_city, 9)
    np.testing.assert_array_equal(a.frame_poses, b.frame_poses)
    assert not np.array_equal(a.frame_poses, F.sequence(medium_city, 10).frame_poses)


def test_indoor_flight_at_half_a_metre():
    c = C.generate("indoor", 2)
    for seed in range(3):
        fl = F.sequence(c, seed, T=8, sub=4)
        assert fl.altitude == pytest.approx(0.5)
        assert F.is_free(c, fl, clearance=0.25, v_margin=0.05)


def test_fixed_altitude_and_pitch(medium_city):
    fl = F.fly(medium_city, 1, 20, altitude=28.0, pitch_deg=25.0)
    assert fl.altitude == 28.0 and fl.pitch == pytest.approx(np.deg2rad(25.0))
