"""The pipeline tests fly in the simulator's small shared scenes."""

from tests.sim.conftest import medium_city, small_city  # noqa: F401  (fixtures)
