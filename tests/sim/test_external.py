"""External styles: the user's city (any file common.cityio.load_city reads) in the registry, and a real
city (GeoTIFF) as a dataset split, regenerated from the manifest."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from common.window import WindowSpec, cut_window
from pipeline import dataset as D
from pipeline.cli import main
from sim import city as C
from sim import realcity
from sim.disturb import disturb_city
from sim.flight import sequence
from tests.sim.test_realcity import labelled_raster

HAG = os.path.join(os.path.dirname(__file__), "../../../shared/data/real/alexandria_ndsm/hag.tif")
HAG = os.path.abspath(HAG) if os.path.exists(HAG) else "/work/shared/data/real/alexandria_ndsm/hag.tif"
FOOTPRINTS = os.path.join(os.path.dirname(HAG), "buildings.geojson")
needs_alexandria = pytest.mark.skipif(
    not os.path.exists(HAG), reason="needs ../shared/data/real/alexandria_ndsm"
)
NAME = "alex_test"


def test_every_kind_registers_with_its_options_and_is_imported_once(tmp_path, monkeypatch):
    """The registry records kind, sha256 and load options, and imports a file once per process."""
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    monkeypatch.setattr(C, "_LOADED", {})
    calls = []

    def fake_load_city(path, **kw):
        calls.append((path, kw))
        return labelled_raster(res=kw.get("res") or 2.0)

    monkeypatch.setattr(realcity, "load_city", fake_load_city)
    (tmp_path / "scan.laz").write_bytes(b"laz")
    (tmp_path / "model.city.json").write_text("{}")
    (tmp_path / "tiles").mkdir()
    (tmp_path / "tiles" / "a.gml").write_text("<a/>")
    (tmp_path / "fp.geojson").write_text("{}")
    kinds = {
        "pc": ("scan.laz", "las"),
        "cj": ("model.city.json", "cityjson"),
        "gml": ("tiles", "citygml"),
    }
    for name, (f, kind) in kinds.items():
        e = C.register_external(name, str(tmp_path / f), res=2.0, footprints=str(tmp_path / "fp.geojson"))
        assert e["kind"] == kind and e["path"] == str(tmp_path / f) and len(e["sha256"]) == 64
        assert e["options"] == {
            "res": 2.0,
            "dtm": None,
            "footprints": str(tmp_path / "fp.geojson"),
            "allow_no_crs": False,
        }
    for _ in range(2):
        city = C.generate("pc", seed=3)
    # 100 x 100 cells of 2 m: set in open ground up to sim.realcity.MIN_SIDE_M (240 m) a side
    assert city.style == "pc" and city.height_map().shape == (120, 120) and city.instance.max() == 3
    assert len(calls) == 1 and calls[0][1]["footprints"] == str(tmp_path / "fp.geojson")
    C.generate("gml", 0)
    assert len(calls) == 2  # another file: imported once more
    # a folder's checksum covers its files
    before = C.EXTERNAL_STYLES["gml"]["sha256"]
    (tmp_path / "tiles" / "a.gml").write_text("<b/>")
    assert C.file_sha256(str(tmp_path / "tiles")) != before
    with pytest.raises(FileNotFoundError, match="dtm"):
        C.register_external("x", str(tmp_path / "scan.laz"), dtm=str(tmp_path / "missing.tif"))
    with pytest.raises(ValueError, match="res"):
        C.register_external("x", str(tmp_path / "scan.laz"), res=0.0)


@needs_alexandria
def test_alexandria_through_the_registry_with_its_footprints(monkeypatch):
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    e = C.register_external("alexandria", HAG, footprints=FOOTPRINTS)
    assert e["kind"] == "raster" and e["options"]["footprints"] == FOOTPRINTS
    city = C.generate("alexandria", 0)
    src = C.external_source("alexandria")
    assert city.height_map().shape == src.hag.shape == (259, 283) and city.nav_res == src.res
    np.testing.assert_allclose(city.height_map(), np.maximum(np.nan_to_num(src.hag), 0.0), atol=1e-6)
    n_fp = len(json.loads(open(FOOTPRINTS).read())["features"])
    assert city.instance.max() == len(np.unique(src.building_id[src.building_id > 0])) > 20
    assert city.instance.max() <= n_fp + 1


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    out = tmp_path_factory.mktemp("real") / "ds"
    argv = ["dataset", "--out", str(out), "--train-seqs", "0", "--val-seqs", "0", "--test-seqs", "2"]
    argv += ["--seqs-per-shard", "2", "--T", "3", "--sub", "4", "--width", "64", "--height", "64"]
    argv += ["--geotiff", f"{NAME}={HAG}", "--test-disturb", "0.3", "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    return out


@needs_alexandria
def test_manifest_records_the_external_style(real):
    man = json.loads((real / "manifest.json").read_text())
    e = man["external_styles"][NAME]
    assert e["kind"] == "raster" and e["path"] == HAG and e["sha256"] == C.file_sha256(HAG)
    assert e["map_res"] == man["map_res"] == C.external_source(NAME).res and e["shape"] == [259, 283]
    assert e["sources"] and e["crs"].startswith("EPSG:")
    assert os.path.normpath(os.path.join(real, e["relpath"])) == HAG
    assert man["splits"]["test"]["styles"] == [NAME]
    assert man["config"]["external"][NAME]["sha256"] == e["sha256"]
    # datasets without external styles keep their old configuration (resume stays possible)
    assert "external" not in D._config_json(D.DatasetConfig(out="x"))


@needs_alexandria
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


@needs_alexandria
def test_evaluation_redisturbs_the_external_city(real, monkeypatch):
    from pipeline import evaluate as E

    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    monkeypatch.setattr(E, "_CITY", {})
    E._register_external_styles(real)
    z = D.load_shard(D.shard_paths(str(real), "test")[0])
    pri = E.sim_priors(z, 0.3, int(z["disturb_seed"][0]), WindowSpec(20, 2.0), seqs=[0])
    assert pri is not None
    np.testing.assert_array_equal(pri[0], z["prior_window"][0])


@needs_alexandria
def test_annotator_regenerates_the_external_city(real, monkeypatch):
    from pipeline.annotate import annotate_shard, sidecar_path
    from services.slam.config import TrackerConfig

    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    shard = Path(D.shard_paths(str(real), "test")[0])
    r = annotate_shard(shard, TrackerConfig(), size=(64, 64), preroll=0)
    assert r["render_diff"] < 1.0 and sidecar_path(shard).exists()


@needs_alexandria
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
