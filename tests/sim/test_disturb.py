import numpy as np
import pytest

from sim import disturb as D


@pytest.fixture(scope="module")
def maps(medium_city):
    c = medium_city
    return c.height_map(), c.instance_map(), c.ground_map()


@pytest.mark.parametrize("target", [0.0, 0.05, 0.2, 0.4, 0.6, 0.8])
def test_achieved_share_is_close_to_target(maps, target):
    true, inst, ground = maps
    d = D.disturb(true, inst, target, seed=4, ground=ground)
    assert d.share == pytest.approx(D.wrong_share(d.prior, true))
    assert target <= d.share <= target + 0.015
    assert d.prior.dtype == np.float32 and d.prior.shape == true.shape
    assert np.all(d.prior >= 0)
    if target == 0.0:
        np.testing.assert_array_equal(d.prior, true)


def test_uses_all_five_manipulations(maps):
    true, inst, ground = maps
    d = D.disturb(true, inst, 0.4, seed=1, ground=ground)
    assert all(d.counts[k] > 0 for k in D.KINDS)
    # 10 m steps: every height change is a multiple of... at least the step where a building grew taller
    diff = d.prior - true
    assert diff.max() >= D.STEP_M - 1e-3


def test_deterministic_and_seed_dependent(maps):
    true, inst, ground = maps
    a = D.disturb(true, inst, 0.3, seed=7, ground=ground).prior
    b = D.disturb(true, inst, 0.3, seed=7, ground=ground).prior
    c = D.disturb(true, inst, 0.3, seed=8, ground=ground).prior
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_disturb_city_and_bad_target(medium_city):
    d = D.disturb_city(medium_city, 0.25, seed=2)
    assert 0.25 <= d.share < 0.27
    with pytest.raises(ValueError):
        D.disturb_city(medium_city, 1.2, seed=2)
