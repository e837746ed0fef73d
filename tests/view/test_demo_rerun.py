"""The demo's ``--rerun FILE.rrd``: services.view on the demo's router, the true map added, the file
complete; a bad value is refused before anything starts. (`make demo` itself runs without it.)"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pipeline import demo
from proto import HeightMapTile, keys
from services.runtime.service import Service
from tests.conftest import client_config, start_router, wait_until
from tests.view.rrd import map_heights, read_rrd

pytestmark = pytest.mark.integration


def test_rerun_takes_an_rrd_file_or_spawn_only():
    assert demo.DemoConfig(rerun="runs/x.rrd").rerun == "runs/x.rrd" and demo.DemoConfig(rerun="spawn")
    with pytest.raises(ValueError, match="an .rrd file or 'spawn'"):
        demo.DemoConfig(rerun="x.png")
    assert demo.start_view(demo.DemoConfig(), "tcp/127.0.0.1:1") is None  # no --rerun: no view


def test_start_and_stop_view_record_the_flight_and_the_true_map(spawn, tmp_path, capsys):
    endpoint = start_router(spawn)
    out = tmp_path / "flight.rrd"
    view = demo.start_view(demo.DemoConfig(rerun=str(out)), endpoint)
    assert view is not None
    h = np.full((4, 6), 5.0, np.float32)
    tile = HeightMapTile(drone_id="d1", version=1, x0=10.0, y0=20.0, res=2.0, grid_rows=4, grid_cols=6,
                         row0=0, col0=0, heights=h, confidence=np.ones_like(h), stamp=100.0)  # fmt: skip
    with Service(client_config(endpoint, "mapper-standin", "t1")) as svc:
        assert svc.wait_matching(keys.update_key("d1"), timeout=20.0)
        svc.publish(keys.update_key("d1"), tile)
        assert wait_until(lambda: view.counters()["tiles_merged"] == 1, timeout=20.0)
    truth = np.arange(24, dtype=np.float32).reshape(4, 6)
    demo.stop_view(view, SimpleNamespace(true_map=truth, origin=(10.0, 20.0), res=2.0), str(out))
    assert f"wrote {out}" in capsys.readouterr().out
    rows = read_rrd(out)
    np.testing.assert_allclose(map_heights(rows, 10.0, 20.0, 2.0, (4, 6)), h)
    (true_map,) = rows["/world/true_map"]
    np.testing.assert_allclose(np.asarray(true_map["Mesh3D:vertex_positions"])[:, 2], truth.ravel())
