import json
import os

import cv2
import numpy as np
import pytest

from common import shards
from common.geotiff import write_geotiff
from common.window import WindowSpec, carry_index, cut_window
from pipeline import dataset as D
from pipeline.cities import CityLoad
from pipeline.cli import main
from pipeline.missions import mission_flight
from sim import city as C
from sim.disturb import disturb_city
from sim.flight import sequence


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ds") / "ds")
    cfg = D.DatasetConfig(
        out=out,
        train_seqs=3,
        val_seqs=1,
        test_seqs=1,
        T=3,
        sub=2,
        seqs_per_shard=2,
        size_m=256,
        workers=2,
        train_disturb=(0.1, 0.5),
    )
    man = D.build(cfg, progress=False)
    return cfg, man


def test_shards_follow_the_contract(tiny):
    cfg, man = tiny
    paths = D.shard_paths(cfg.out, "train")
    assert [os.path.basename(p) for p in paths] == ["shard_00000.npz", "shard_00001.npz"]
    z = D.load_shard(paths[0])
    S, T, W = 2, 3, 20
    want = {
        "images": (np.uint8, (S, T, 224, 224, 3)),
        "depths": (np.float16, (S, T, 224, 224)),
        "world_T_camera": (np.float32, (S, T, 4, 4)),
        "intrinsics": (np.float32, (S, T, 4)),
        "drone_pose": (np.float32, (S, T, 3)),
        "gt_window": (np.float32, (S, T, W, W)),
        "prior_window": (np.float32, (S, T, W, W)),
        "carry_idx": (np.int32, (S, T, W, W)),
        "frame_poses": (np.float32, (S, T * 2, 4, 4)),
        "city_seed": (np.int64, (S,)),
        "disturb_share": (np.float32, (S,)),
        "disturb_seed": (np.int64, (S,)),
    }
    for k, (dt, shape) in want.items():
        assert z[k].dtype == dt and z[k].shape == shape, k
    assert z["style"].shape == (S,) and z["style"][0] in C.TRAIN_STYLES
    assert np.all(z["carry_idx"][:, 0] == -1) and (z["carry_idx"][:, 1:] >= 0).any()
    np.testing.assert_array_equal(z["world_T_camera"], z["frame_poses"][:, 1::2])
    assert np.all((z["disturb_share"] >= 0.1) & (z["disturb_share"] <= 0.52))
    rec = shards.read_shard(paths[0])  # the simulator writes the format's keys in the table's order
    assert list(z) == [k for k in shards.SHARD_KEYS if k != "flight_kind"] and rec.key_order == tuple(z)
    assert (rec.S, rec.T, rec.sub, rec.window_size) == (S, T, 2, W)
    assert rec.altitude.dtype == np.float32 and rec.flight_seed.dtype == np.int64
    assert not [f for f in os.listdir(os.path.dirname(paths[0])) if ".tmp" in f]  # renamed into place


def test_sequence_regenerates_from_stored_seeds(tiny):
    cfg, _ = tiny
    z = D.load_shard(D.shard_paths(cfg.out, "train")[1])
    city = C.generate(str(z["style"][0]), int(z["city_seed"][0]), size_m=256)
    fl = sequence(city, int(z["flight_seed"][0]), T=3, sub=2)
    np.testing.assert_allclose(fl.frame_poses, z["frame_poses"][0], atol=1e-4)
    spec = WindowSpec()
    x, y, yaw = fl.drone_poses[fl.moment_frames[2]]
    np.testing.assert_array_equal(
        cut_window(city.height_map(), city.origin, 2.0, (x, y), yaw, spec), z["gt_window"][0, 2]
    )
    prior = disturb_city(city, float(z["disturb_target"][0]), int(z["disturb_seed"][0])).prior
    np.testing.assert_array_equal(
        cut_window(prior, city.origin, 2.0, (x, y), yaw, spec), z["prior_window"][0, 2]
    )
    x1, y1, yaw1 = fl.drone_poses[fl.moment_frames[1]]
    np.testing.assert_array_equal(carry_index((x1, y1), yaw1, (x, y), yaw, spec), z["carry_idx"][0, 2])
    assert np.all(np.isfinite(z["gt_window"]))


def test_manifest_and_resume(tiny):
    cfg, man = tiny
    m = json.load(open(os.path.join(cfg.out, "manifest.json")))
    assert m == shards.read_manifest(cfg.out) and m["format"] == shards.MANIFEST_FORMAT
    assert m["complete"] and m["T"] == 3 and m["window"] == {"size": 20, "cell": 2.0}
    assert m["splits"]["train"]["n_sequences"] == 3 and m["splits"]["val"]["styles"] == list(C.VAL_STYLES)
    assert m["splits"]["test"]["disturb_target"]["low"] == 0.3
    assert abs(m["splits"]["val"]["disturb_share_achieved"]["mean"] - 0.3) < 0.02
    p = D.shard_paths(cfg.out, "val")[0]
    before = os.stat(p).st_mtime_ns
    D.build(cfg, progress=False)  # everything present: nothing rewritten
    assert os.stat(p).st_mtime_ns == before
    with pytest.raises(ValueError):
        D.build(
            D.DatasetConfig(out=cfg.out, train_seqs=1, val_seqs=0, test_seqs=0, size_m=256), progress=False
        )


def test_disturbance_shares_take_one_value_or_lo_hi(tmp_path):
    out = str(tmp_path / "d")
    cfg = D.DatasetConfig(out=out, test_disturb=(0.2,), train_disturb=(0.1, 0.5))  # type: ignore[arg-type]
    assert cfg.test_disturb == (0.2, 0.2) and cfg.train_disturb == (0.1, 0.5)
    assert cfg.val_disturb == (0.3, 0.3)
    every = D.DatasetConfig(out=out, disturb=(0.4,))
    assert every.train_disturb == every.val_disturb == every.test_disturb == (0.4, 0.4)
    with pytest.raises(ValueError, match="lo hi"):
        D.DatasetConfig(out=out, test_disturb=(0.1, 0.2, 0.3))  # type: ignore[arg-type]
    # the manifest records what was written, not how the command spelled it
    assert "disturb" not in D._config_json(every) and every.progress is True


def test_cli_city_and_preview(tmp_path):
    out = str(tmp_path / "m.npz")
    assert main(["city", "--style", "lowrise_water", "--seed", "2", "--size-m", "128", "--out", out]) == 0
    z = np.load(out)
    assert z["heights"].shape == (64, 64) and float(z["res"]) == 2.0
    png = str(tmp_path / "p.png")
    assert (
        main(
            [
                "preview",
                "--style",
                "sprawl_blocks",
                "--seed",
                "1",
                "--size-m",
                "256",
                "--frames",
                "2",
                "--out",
                png,
            ]
        )
        == 0
    )
    assert cv2.imread(png).shape[0] >= 256


def test_bad_config():
    with pytest.raises(ValueError):
        D.DatasetConfig(out="x", train_disturb=(0.5, 0.2))
    with pytest.raises(ValueError):
        D.DatasetConfig(out="x", train_styles=("atlantis",))


def test_mission_share_writes_mission_flights(tmp_path):
    cfg = D.DatasetConfig(
        out=str(tmp_path / "m"),
        train_seqs=2,
        val_seqs=1,
        test_seqs=0,
        T=3,
        sub=2,
        seqs_per_shard=2,
        size_m=256,
        workers=1,
        mission_share=1.0,
    )
    man = D.build(cfg, progress=False)
    assert man["config"]["mission_share"] == 1.0
    z = D.load_shard(D.shard_paths(cfg.out, "train")[0])
    assert list(z["flight_kind"]) == ["mission", "mission"]
    assert "flight_kind" not in D.load_shard(D.shard_paths(cfg.out, "val")[0])  # val: street flights
    city = C.generate(str(z["style"][0]), int(z["city_seed"][0]), size_m=256)
    prior = disturb_city(city, float(z["disturb_target"][1]), int(z["disturb_seed"][1])).prior
    fl = mission_flight(city, prior, int(z["flight_seed"][1]), 6, sub=2)
    np.testing.assert_allclose(fl.frame_poses, z["frame_poses"][1], atol=1e-4)
    with pytest.raises(ValueError, match="mission_share"):
        D.DatasetConfig(out="x", mission_share=1.5)


def test_street_only_manifest_has_no_mission_key(tiny):
    cfg, man = tiny
    assert "mission_share" not in man["config"]


def _town(path, res: float, n: int) -> str:
    """A height-above-ground GeoTIFF of ``n`` x ``n`` cells at ``res`` metres with a dozen buildings."""
    rng = np.random.default_rng(3)
    h = np.zeros((n, n), np.float32)
    side = int(24 / res)
    for _ in range(12):
        r, c = rng.integers(2, n - side - 2, 2)
        h[r : r + side, c : c + side] = rng.uniform(8.0, 40.0)
    write_geotiff(path, h, (500000.0, 4000000.0), res, "EPSG:32633")
    return str(path)


def test_cli_city_and_preview_of_a_city_file(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    tif = _town(tmp_path / "my town.tif", 2.0, 200)  # 400 m x 400 m
    out = str(tmp_path / "m.npz")
    assert main(["city", "--file", tif, "--seed", "2", "--out", out]) == 0
    z = np.load(out)
    assert z["heights"].shape == (200, 200) and float(z["res"]) == 2.0 and str(z["style"]) == "my_town"
    assert main(["city", "--file", tif, "--city-load.res", "4", "--out", out]) == 0
    assert np.load(out)["heights"].shape == (100, 100) and float(np.load(out)["res"]) == 4.0
    png = str(tmp_path / "p.png")
    assert main(["preview", "--file", tif, "--frames", "2", "--out", png]) == 0
    assert cv2.imread(png).shape[0] >= 256
    for bad in (["city", "--out", out], ["city", "--style", "sprawl_blocks", "--file", tif, "--out", out]):
        with pytest.raises(SystemExit):
            main(bad)


def test_manifest_records_the_citys_own_resolution_kind_and_sources(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    tif = _town(tmp_path / "town.tif", 1.0, 300)  # 300 m x 300 m at 1 m
    out = tmp_path / "ds"
    argv = ["dataset", "--out", str(out), "--train-seqs", "0", "--val-seqs", "0", "--test-seqs", "2"]
    argv += ["--seqs-per-shard", "2", "--T", "2", "--sub", "2", "--width", "32", "--height", "32"]
    argv += ["--city", f"town={tif}", "--workers", "1", "--no-progress"]
    assert main(argv) == 0
    man = json.loads((out / "manifest.json").read_text())
    e = man["external_styles"]["town"]
    assert man["map_res"] == e["map_res"] == 1.0  # the city's own cells, not the procedural 2 m
    assert e["kind"] == "raster" and e["shape"] == [300, 300] and e["sources"] == [tif]
    assert e["sha256"] == C.file_sha256(tif) and e["crs"] == "EPSG:32633"
    assert man["splits"]["test"]["styles"] == ["town"]
    assert man["config"]["external"]["town"] == {"path": tif, "sha256": e["sha256"]}  # default options
    z = D.load_shard(D.shard_paths(str(out), "test")[0])
    assert set(z["style"]) == {"town"}
    # registered again from the manifest (what vgf-eval and the annotator do), with the options
    monkeypatch.setattr(C, "EXTERNAL_STYLES", {})
    assert D.register_from_manifest(str(out))["town"]["kind"] == "raster"
    assert C.generate("town", int(z["city_seed"][0])).height_map().shape == (300, 300)
    # import options are part of the dataset's content
    cfg = D.DatasetConfig(out=str(tmp_path / "x"), city=[f"town={tif}"], city_load=CityLoad(res=2.0))
    assert cfg.external["town"]["options"]["res"] == 2.0 and cfg.test_styles == ("town",)
    assert D._config_json(cfg)["external"]["town"]["options"]["res"] == 2.0
