"""External styles: a real city (GeoTIFF) as a dataset split, regenerated from the manifest."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from common.window import WindowSpec, cut_window
from pipeline import dataset as D
from pipeline.cli import main
from sim import city as C
from sim.disturb import disturb_city
from sim.flight import sequence

HAG = os.path.join(os.path.dirname(__file__), "../../../shared/data/real/alexandria_ndsm/hag.tif")
HAG = os.path.abspath(HAG) if os.path.exists(HAG) else "/work/shared/data/real/alexandria_ndsm/hag.tif"
pytestmark = pytest.mark.skipif(not os.path.exists(HAG), reason="needs ../shared/data/real/alexandria_ndsm")
NAME = "alex_test"


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "ds"
    argv = ["dataset", "--out", str(out), "--train-seqs", "0", "--val-seqs", "0", "--test-seqs", "2"]
    argv += ["--seqs-per-shard", "2", "--T", "3", "--sub", "4", "--width", "64", "--height", "64"]
    argv += ["--geotiff", f"{NAME}={HAG}", "--test-disturb", "0.3", "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    return out


def test_manifest_records_the_external_style(real):
    man = json.loads((real / "manifest.json").read_text())
    e = man["external_styles"][NAME]
    assert e["kind"] == "geotiff" and e["path"] == HAG and e["sha256"] == C.file_sha256(HAG)
    assert os.path.normpath(os.path.join(real, e["relpath"])) == HAG
    assert man["splits"]["test"]["styles"] == [NAME]
    assert man["config"]["external"][NAME]["sha256"] == e["sha256"]
    # datasets without external styles keep their old configuration (resume stays possible)
    assert "external" not in D._config_json(D.DatasetConfig(out="x"))


def test_regenerated_city_matches_the_stored_windows(real, monkeypatch):
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    z = D.load_shard(D.shard_paths(str(real), "test")[0])
    with pytest.raises(ValueError):
        C.generate(NAME, int(z["city_seed"][0]))
    assert set(D.register_from_manifest(str(real))) == {NAME}
    spec = WindowSpec(20, 2.0)
    city = C.generate(str(z["style"][0]), int(z["city_seed"][0]))
    true = city.height_map()
    assert np.isfinite(true).all() and city.instance.max() > 0
    for s in range(z["gt_window"].shape[0]):
        fl = sequence(city, int(z["flight_seed"][s]), T=3, sub=4)
        np.testing.assert_allclose(fl.frame_poses, z["frame_poses"][s], atol=1e-4)
        prior = disturb_city(city, float(z["disturb_target"][s]), int(z["disturb_seed"][s])).prior
        for t in range(3):
            x, y, yaw = (float(v) for v in z["drone_pose"][s, t])
            gt = cut_window(true, city.origin, city.nav_res, (x, y), yaw, spec)
            np.testing.assert_array_equal(gt, z["gt_window"][s, t])
            pw = cut_window(prior, city.origin, city.nav_res, (x, y), yaw, spec)
            np.testing.assert_array_equal(pw, z["prior_window"][s, t])


def test_evaluation_redisturbs_the_external_city(real, monkeypatch):
    from pipeline import evaluate as E

    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    monkeypatch.setattr(E, "_CITY", {})
    E._register_external_styles(real)
    z = D.load_shard(D.shard_paths(str(real), "test")[0])
    pri = E.sim_priors(z, 0.3, int(z["disturb_seed"][0]), WindowSpec(20, 2.0), seqs=[0])
    assert pri is not None
    np.testing.assert_array_equal(pri[0], z["prior_window"][0])


def test_annotator_regenerates_the_external_city(real, monkeypatch):
    from pipeline.annotate import annotate_shard, sidecar_path
    from services.slam.config import TrackerConfig

    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    shard = Path(D.shard_paths(str(real), "test")[0])
    r = annotate_shard(shard, TrackerConfig(), size=(64, 64), preroll=0)
    assert r["render_diff"] < 1.0 and sidecar_path(shard).exists()


def test_moved_or_changed_raster(real, tmp_path, monkeypatch):
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    man = json.loads((real / "manifest.json").read_text())
    moved = tmp_path / "a" / "b"
    moved.mkdir(parents=True)
    e = man["external_styles"][NAME]
    e["path"] = "/nonexistent/hag.tif"
    e["relpath"] = os.path.relpath(HAG, moved)
    (moved / "manifest.json").write_text(json.dumps(man))
    assert D.register_from_manifest(str(moved))[NAME]["path"] == HAG  # found relative to the dataset
    e["sha256"] = "0" * 64
    (moved / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(ValueError, match="sha256"):
        D.register_from_manifest(str(moved))
    with pytest.raises(ValueError):
        C.register_external("midrise_trees", HAG)  # a procedural style's name
    with pytest.raises(SystemExit):
        main(["dataset", "--out", str(tmp_path / "x"), "--geotiff", "no-equals-sign"])
