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


def _lowrise(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 128 x 128 low-rise city at 2 m: 36 houses of 4-9 m on 8 x 8-cell lots."""
    rng = np.random.default_rng(seed)
    true = np.zeros((128, 128), np.float32)
    inst = np.zeros((128, 128), np.int32)
    k = 0
    for r in range(4, 124, 20):
        for c in range(4, 124, 20):
            k += 1
            true[r : r + 8, c : c + 8] = rng.uniform(4.0, 9.0)
            inst[r : r + 8, c : c + 8] = k
    return true, inst, np.zeros_like(true)


@pytest.mark.parametrize("target", [0.1, 0.3])
def test_city_scale_draws_errors_from_the_city_itself(target):
    true, inst, ground = _lowrise()
    city = D.disturb(true, inst, target, seed=3, ground=ground, scale="city")
    paper = D.disturb(true, inst, target, seed=3, ground=ground)
    assert target <= city.share <= target + 0.03 and target <= paper.share <= target + 0.03
    assert city.counts["create"] > 0 and city.counts["height_up"] > 0
    raised = (city.prior > true + 1e-3) & (inst > 0)  # some house really grew (to a taller one's top)
    assert raised.any() and city.prior[raised].max() <= true.max() + 1e-4
    # city scale: nothing above the city's own tallest house; the paper's rule adds 10-60 m towers
    assert city.prior.max() <= true.max() + 1e-4
    assert paper.prior.max() >= true.max() + D.STEP_M - 1e-3
    np.testing.assert_array_equal(
        city.prior, D.disturb(true, inst, target, seed=3, ground=ground, scale="city").prior
    )


def test_city_scale_of_a_city_without_buildings_is_the_papers_rule():
    true = np.zeros((64, 64), np.float32)
    inst = np.zeros((64, 64), np.int32)
    a = D.disturb(true, inst, 0.2, seed=1, scale="city").prior
    np.testing.assert_array_equal(a, D.disturb(true, inst, 0.2, seed=1).prior)
    with pytest.raises(ValueError, match="scale"):
        D.disturb(true, inst, 0.2, seed=1, scale="huge")
