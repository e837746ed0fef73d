"""A renderable city from a real height raster (``sim.city.city_from_geotiff``)."""

import os

import numpy as np
import pytest

from common import geotiff as G
from sim import city as C
from sim import flight as F
from sim import render as R
from tests.common.test_geotiff import HAG


@pytest.mark.skipif(not os.path.exists(HAG), reason="shared Alexandria data not present")
def test_alexandria_can_be_flown_and_rendered():
    c = C.city_from_geotiff(HAG)
    assert c.height_map().shape == (259, 283)
    np.testing.assert_allclose(c.height_map(), np.nan_to_num(G.read_geotiff(HAG).heights), atol=1e-6)
    assert c.instance.max() > 20
    fl = F.sequence(c, 0, T=2, sub=4, margin_m=40.0)
    assert F.is_free(c, fl)
    rgb, depth = R.render(c, fl.frame_poses[-1], width=64, height=64)
    assert np.isfinite(depth).mean() > 0.3 and rgb.std() > 10
