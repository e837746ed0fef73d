"""The simulated drone's kinematics and path following."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.kinematics import Body, Kinematics, PathFollower, wrap_angle


def test_flies_a_straight_path_at_its_speed():
    kin = Kinematics(speed=5.0, fps=10.0)
    body = Body(0.0, 0.0, 20.0, yaw=0.0)
    f = PathFollower(kin)
    f.set_path(np.array([[0.0, 0.0, 20.0], [10.0, 0.0, 20.0], [20.0, 0.0, 20.0]]), body)
    flown = [f.step(body) for _ in range(10)]
    assert flown == pytest.approx([0.5] * 10)
    assert (body.x, body.y) == pytest.approx((5.0, 0.0))
    for _ in range(40):
        f.step(body)
    assert f.done and (body.x, body.y) == pytest.approx((20.0, 0.0))


def test_turns_on_the_spot_before_flying_a_sharp_corner():
    kin = Kinematics(speed=5.0, fps=10.0, max_yaw_rate=math.radians(90), turn_in_place=math.radians(50))
    body = Body(0.0, 0.0, 20.0, yaw=0.0)
    f = PathFollower(kin)
    f.set_path(np.array([[0.0, 0.0], [0.0, 10.0]]), body)  # 90 degrees to the left
    moved = [f.step(body) for _ in range(10)]
    # 9 degrees per frame: no translation until the error is under 50 degrees (after 5 frames)
    assert moved[:4] == [0.0] * 4
    assert moved[-1] == pytest.approx(0.5)
    assert wrap_angle(body.yaw - math.pi / 2) == pytest.approx(0.0, abs=1e-9)


def test_following_a_diagonal_stays_in_the_planned_2x2_block():
    """From anywhere in cell (0, 0) to the centre of cell (1, 1): only cells (0..1, 0..1) are crossed."""
    rng = np.random.default_rng(0)
    res = 2.0
    kin = Kinematics(speed=5.0, fps=10.0, turn_in_place=math.pi)
    for _ in range(50):
        body = Body(*rng.uniform(0.0, res, 2), 20.0, yaw=math.pi / 4)
        f = PathFollower(kin)
        f.set_path(np.array([[1.0, 1.0], [3.0, 3.0]]), body)
        pts = [(body.x, body.y)]
        while not f.done:
            x0, y0 = body.x, body.y
            f.step(body)
            pts += [(x0 + t * (body.x - x0), y0 + t * (body.y - y0)) for t in np.linspace(0, 1, 9)]
        cells = {(math.floor(y / res), math.floor(x / res)) for x, y in pts}
        assert cells <= {(0, 0), (0, 1), (1, 0), (1, 1)}
        assert (body.x, body.y) == pytest.approx((3.0, 3.0))


def test_camera_looks_along_the_heading_pitched_down():
    kin = Kinematics(pitch=math.radians(30.0), camera_up=0.2)
    T = Body(10.0, 5.0, 20.0, yaw=math.pi / 2).camera(kin)
    assert T[:3, 3] == pytest.approx([10.0, 5.0, 20.2])
    z = T[:3, 2]  # optical axis
    assert z == pytest.approx([0.0, math.cos(math.radians(30)), -math.sin(math.radians(30))], abs=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_bad_kinematics_are_rejected_by_name():
    with pytest.raises(ValueError, match="speed"):
        Kinematics(speed=0.0)
    with pytest.raises(ValueError, match="pitch"):
        Kinematics(pitch=2.0)
