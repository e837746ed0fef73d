"""Fixtures of the log tests: a small simulated city, an episode in it, and a flight over it."""

from __future__ import annotations

import math

import pytest

from pipeline import episodes as E
from sim import city as simcity
from tests.logtools.flights import Flight

ALTITUDE = 20.0
"""The planner's flight altitude (the episode's)."""


@pytest.fixture(scope="session")
def city_episode():
    """A 256 m test city and a 60-80 m episode in it whose prior is right (the identity model keeps it)."""
    city = simcity.generate("sprawl_blocks", 9001, size_m=256.0)
    ep = E.make_episode(city, 5, ALTITUDE, disturb_share=0.0, dist_m=(60.0, 80.0))
    return city, ep


@pytest.fixture(scope="session")
def flight(city_episode) -> Flight:
    """Three seconds from the episode's start towards its goal, 30 m up, 30 images."""
    _, ep = city_episode
    heading = math.atan2(ep.goal[1] - ep.start[1], ep.goal[0] - ep.start[0])
    return Flight(start=ep.start, heading=heading)
