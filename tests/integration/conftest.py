"""Fixtures of the closed-loop tests: the whole stack as real processes on a free localhost port."""

from __future__ import annotations

import pytest

from pipeline import episodes as E
from services.launcher import Launcher
from sim import city as simcity
from tests.integration.models import identity_vgf_onnx, loop_stack_config

ALTITUDE = 20.0


@pytest.fixture(scope="session")
def stand_in_model(tmp_path_factory):
    """The identity VGF-Net ONNX (the fused map stays the prior): the loop, not the model, is under test."""
    return identity_vgf_onnx(tmp_path_factory.mktemp("model") / "identity.onnx")


@pytest.fixture
def stack(tmp_path, stand_in_model):
    """Router + SLAM (drone d1) + mapper + planner, each its own process, started by the launcher."""
    launcher = Launcher(loop_stack_config(tmp_path, stand_in_model, ALTITUDE))
    try:
        launcher.start()
        yield launcher
    finally:
        launcher.stop()


@pytest.fixture(scope="session")
def short_episode():
    """A ~70 m flight in a small test-style city whose prior is right (so the identity model is enough)."""
    city = simcity.generate("sprawl_blocks", 9001, size_m=256.0)
    ep = E.make_episode(city, 5, ALTITUDE, disturb_share=0.0, dist_m=(60.0, 80.0))
    return city, ep
