"""Mission flights (pipeline.missions): the prior's planned path, flown like an episode, up to an obstacle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.episodes import costmap_for, make_episode
from pipeline.missions import mission_flight
from pipeline.runner import first_blocked
from sim.disturb import disturb_city
from sim.flight import FlightError
from sim.kinematics import Kinematics


def _blocked(city, alt):
    return city.height_map() + np.float32(costmap_for(city.indoor, alt).clearance) >= np.float32(alt)


def test_mission_flight_is_free_smooth_and_deterministic(small_city) -> None:
    prior = disturb_city(small_city, 0.4, 11).prior
    a = mission_flight(small_city, prior, 3, 24, sub=4)
    b = mission_flight(small_city, prior, 3, 24, sub=4)
    np.testing.assert_array_equal(a.drone_poses, b.drone_poses)
    assert a.n_frames == 24 and a.frame_poses.shape == (24, 4, 4) and a.sub == 4
    assert 10.0 <= a.altitude <= 30.0 and math.radians(20) <= a.pitch <= math.radians(40)
    step = Kinematics().step_m
    moves = np.hypot(*np.diff(a.drone_poses[:, :2], axis=0).T)
    assert moves.max() <= step + 1e-9
    blocked = _blocked(small_city, a.altitude)
    for p, q in zip(a.drone_poses[:-1], a.drone_poses[1:]):
        assert first_blocked(blocked, small_city.origin, small_city.nav_res, p[:2], q[:2]) is None
    # the camera is the drone's: at its position and altitude
    np.testing.assert_allclose(a.frame_poses[:, :2, 3], a.drone_poses[:, :2], atol=1e-6)
    np.testing.assert_allclose(a.frame_poses[:, 2, 3], a.altitude, atol=1e-6)


def test_mission_flight_approaches_an_obstacle_the_prior_lacks(small_city) -> None:
    """With every building deleted from the prior, the planned path runs into one: the stretch ends
    just before the collision, with a blocked cell within one moment of flight ahead."""
    prior = np.zeros_like(small_city.height_map())
    res, step, sub = small_city.nav_res, Kinematics().step_m, 4
    ahead = []
    for seed in range(4):
        fl = mission_flight(small_city, prior, seed, 24, sub=sub, altitude=12.0, approach_share=1.0)
        x, y, yaw = fl.drone_poses[-1]
        blocked = _blocked(small_city, fl.altitude)
        reach = (sub + 2) * step + res
        end = (x + reach * math.cos(yaw), y + reach * math.sin(yaw))
        ahead.append(first_blocked(blocked, small_city.origin, res, (x, y), end) is not None)
    assert sum(ahead) >= 3, ahead


def test_mission_flight_raises_when_no_mission_fits(small_city) -> None:
    prior = np.full_like(small_city.height_map(), 100.0)  # the prior blocks everything
    with pytest.raises(FlightError):
        mission_flight(small_city, prior, 0, 24, max_tries=2)


def test_make_episode_takes_a_given_prior(small_city) -> None:
    prior = disturb_city(small_city, 0.3, 4).prior
    ep = make_episode(small_city, 1, 20.0, prior=prior)
    np.testing.assert_array_equal(ep.prior, prior)
    wrong = np.mean(np.abs(prior - small_city.height_map()) > 1.0)
    assert ep.prior_share == pytest.approx(wrong)
    with pytest.raises(ValueError, match="shape"):
        make_episode(small_city, 1, 20.0, prior=prior[:-1])
