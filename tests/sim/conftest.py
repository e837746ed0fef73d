"""Small scenes shared by the simulator tests (kept small: the whole folder runs in well under a minute)."""

import pytest

from sim import city as C


@pytest.fixture(scope="session")
def small_city() -> C.City:
    return C.generate("highrise_grid", 3, size_m=256)


@pytest.fixture(scope="session")
def medium_city() -> C.City:
    return C.generate("midrise_trees", 5, size_m=512)
