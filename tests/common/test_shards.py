"""The shard format (common/shards.py): round trips keep every array; bad files are refused by name."""

import hashlib
import json
import re
from dataclasses import fields

import numpy as np
import pytest

from common import shards
from common.shards import SHARD_KEYS, SIDECAR_KEYS, Shard, ShardFormatError
from common.window import WindowSpec

S, T, SUB, H, WI, W, N = 2, 3, 2, 6, 8, 5, 4


def _arrays(seed: int = 0, extras: bool = True) -> dict[str, np.ndarray]:
    """A small shard of random values, every key at its format dtype (the simulator's key order)."""
    rng = np.random.default_rng(seed)
    a = {
        "images": rng.integers(0, 256, (S, T, H, WI, 3), dtype=np.uint8),
        "depths": rng.uniform(1, 100, (S, T, H, WI)).astype(np.float16),
        "world_T_camera": rng.normal(size=(S, T, 4, 4)).astype(np.float32),
        "intrinsics": rng.uniform(1, 10, (S, T, 4)).astype(np.float32),
        "drone_pose": rng.normal(size=(S, T, 3)).astype(np.float32),
        "gt_window": rng.uniform(0, 40, (S, T, W, W)).astype(np.float32),
        "prior_window": np.where(rng.random((S, T, W, W)) < 0.2, np.nan, 1.0).astype(np.float32),
        "carry_idx": rng.integers(-1, W * W, (S, T, W, W), dtype=np.int32),
        "frame_poses": rng.normal(size=(S, T * SUB, 4, 4)).astype(np.float32),
        "disturb_share": np.array([0.25, 0.5], np.float32),
        "altitude": np.array([20.0, 30.0], np.float32),
        "pitch": np.array([0.5, 0.6], np.float32),
        "style": np.array(["sprawl_blocks", "lowrise_water"]),
        "city_seed": np.array([7, 2**40], np.int64),
        "flight_seed": np.array([1, 2], np.int64),
        "disturb_seed": np.array([3, 4], np.int64),
        "disturb_target": np.array([0.3, 0.3], np.float32),
        "flight_kind": np.array(["street", "mission"]),
    }
    if not extras:
        a = {k: v for k, v in a.items() if SHARD_KEYS[k].required}
    return a


def _sidecar(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "kp_world": rng.normal(size=(S, T, N, 3)).astype(np.float32),
        "kp_window": rng.uniform(0, W, (S, T, N, 3)).astype(np.float32),
        "kp_valid": rng.random((S, T, N)) < 0.7,
        "kp_sigma": rng.uniform(0, 2, (S, T, N)).astype(np.float32),
        "kp_track": rng.integers(-1, 100, (S, T, N)).astype(np.int64),
        "kp_meta": np.array(json.dumps({"slam_size": [224, 224]})),
    }


def _assert_same(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape, k
        np.testing.assert_array_equal(got[k], v, err_msg=k)


@pytest.mark.parametrize("compress", [True, False])
@pytest.mark.parametrize("extras", [True, False])
def test_round_trip_keeps_keys_order_dtypes_shapes_and_values(tmp_path, compress, extras):
    a = _arrays(extras=extras)
    p = shards.write_shard(shards.shard_path(tmp_path, "train", 3), a, compress=compress)
    assert p == tmp_path / "train" / "shard_00003.npz" and [f.name for f in p.parent.iterdir()] == [p.name]
    _assert_same(shards.load_shard(p), a)
    sh = shards.read_shard(p)
    assert (sh.S, sh.T, sh.sub, sh.window_size) == (S, T, SUB, W)
    assert sh.key_order == tuple(a)
    assert (sh.altitude is None) == (not extras) and str(sh.style[1]) == "lowrise_water"
    _assert_same(sh.arrays(), a)
    # a shard read and written again has the same bytes
    q = shards.write_shard(tmp_path / "again" / "shard_00000.npz", sh, compress=compress)
    assert hashlib.sha256(q.read_bytes()).digest() == hashlib.sha256(p.read_bytes()).digest()
    assert shards.n_sequences(p) == S


def test_writer_key_order_is_kept_and_a_built_record_uses_the_table_order(tmp_path):
    a = _arrays()
    order = ["style", *[k for k in a if k != "style"]]
    p = shards.write_shard(tmp_path / "shard_00000.npz", {k: a[k] for k in order})
    assert list(shards.load_shard(p)) == order
    built = Shard(**{k: a[k] for k in reversed(a)})
    assert built.key_order == () and list(built.arrays()) == list(SHARD_KEYS)


def test_partial_load_reads_and_checks_only_the_keys_asked(tmp_path):
    p = shards.write_shard(tmp_path / "shard_00000.npz", _arrays())
    got = shards.load_shard(p, ("disturb_share", "style"))
    assert list(got) == ["disturb_share", "style"]
    np.testing.assert_array_equal(got["disturb_share"], np.array([0.25, 0.5], np.float32))
    with pytest.raises(ShardFormatError, match=r"shard_00000\.npz: missing key 'kp_world'"):
        shards.load_shard(p, ("kp_world",))


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: a.update(images=a["images"].astype(np.float32)), r"key 'images' has dtype float32.*uint8"),
        (lambda a: a.update(style=a["style"].astype(object)), r"key 'style' has dtype object.*str"),
        (lambda a: a.update(city_seed=a["city_seed"].astype(np.int32)), r"key 'city_seed' has dtype int32"),
        (lambda a: a.update(gt_window=a["gt_window"][..., :4]), r"key 'gt_window' has shape \(2, 3, 5, 4\)"),
        (
            lambda a: a.update(prior_window=a["prior_window"][:, :, :4, :4]),
            r"key 'prior_window'.*W = 4.*W = 5",
        ),
        (lambda a: a.update(intrinsics=a["intrinsics"][..., :3]), r"key 'intrinsics'.*float32 \(S, T, 4\)"),
        (lambda a: a.update(disturb_seed=a["disturb_seed"][:1]), r"key 'disturb_seed'.*S = 1.*S = 2"),
        (lambda a: a.update(depths=a["depths"][None]), r"key 'depths' has shape \(1, 2, 3, 6, 8\)"),
        (lambda a: a.pop("carry_idx"), r"missing key 'carry_idx' \(int32 \(S, T, W, W\)\)"),
        (lambda a: a.update(kp_window=np.zeros(3)), r"unknown key 'kp_window'"),
        (lambda a: a.update(frame_poses=a["frame_poses"][:, :5]), r"'frame_poses' has 5 frames.*T = 3"),
        (lambda a: a.update(flight_kind=np.array(["street", "hover"])), r"'flight_kind' holds \['hover'\]"),
        (lambda a: a.update(pitch=0.5), r"key 'pitch' is a float, not an array"),
    ],
)
def test_writer_refuses_a_wrong_key_dtype_or_shape_and_writes_nothing(tmp_path, change, match):
    a = _arrays()
    change(a)
    p = tmp_path / "train" / "shard_00000.npz"
    with pytest.raises(ShardFormatError, match=re.escape(str(p)) + ".*" + match):
        shards.write_shard(p, a)
    assert not p.parent.exists() or not any(p.parent.iterdir())  # no shard, no temporary file
    with pytest.raises(ShardFormatError, match=match):
        Shard.from_arrays(a)


def test_reader_refuses_a_file_with_a_wrong_dtype_naming_file_and_key(tmp_path):
    a = _arrays()
    a["drone_pose"] = a["drone_pose"].astype(np.float64)
    p = tmp_path / "shard_00000.npz"
    np.savez(p, **a)  # a file written outside the format
    for read in (shards.read_shard, shards.load_shard):
        with pytest.raises(
            ShardFormatError, match=re.escape(str(p)) + r": key 'drone_pose' has dtype float64"
        ):
            read(p)
    (tmp_path / "shard_00001.npz").write_text("not a zip")
    with pytest.raises(ShardFormatError, match=r"shard_00001\.npz: not a readable \.npz"):
        shards.read_shard(tmp_path / "shard_00001.npz")
    with pytest.raises(FileNotFoundError):
        shards.read_shard(tmp_path / "shard_00009.npz")


def test_sidecar_round_trip_and_refusals(tmp_path):
    p = shards.write_shard(tmp_path / "val" / "shard_00000.npz", _arrays())
    side = _sidecar()
    out = shards.write_sidecar(p, side, dims={"S": S, "T": T})
    assert out == tmp_path / "val" / "shard_00000.kp.npz" == shards.sidecar_path(p)
    _assert_same(shards.read_sidecar(p, dims={"S": S, "T": T}), side)
    assert json.loads(str(shards.read_sidecar(p)["kp_meta"])) == {"slam_size": [224, 224]}
    with pytest.raises(ShardFormatError, match=r"kp\.npz: key 'kp_world'.*S = 2.*S = 3 in the shard"):
        shards.read_sidecar(p, dims={"S": 3, "T": T})
    bad = dict(side, kp_valid=side["kp_valid"].astype(np.uint8))
    with pytest.raises(ShardFormatError, match=r"shard_00000\.kp\.npz: key 'kp_valid' has dtype uint8.*bool"):
        shards.write_sidecar(p, bad)
    with pytest.raises(ShardFormatError, match=r"missing key 'kp_track'"):
        shards.write_sidecar(p, {k: v for k, v in side.items() if k != "kp_track"})
    with pytest.raises(ValueError, match="not a shard file name"):
        shards.sidecar_path(out)


def test_list_shards_skips_sidecars_temporary_files_and_other_names(tmp_path):
    for i in (2, 0, 1):
        shards.write_shard(shards.shard_path(tmp_path, "test", i), _arrays(i), compress=False)
    shards.write_sidecar(shards.shard_path(tmp_path, "test", 0), _sidecar())
    for junk in ("shard_00003.npz.tmp123", "shard_00004.kp.npz.tmp.npz", "notes.npz", "shard_x.npz"):
        (tmp_path / "test" / junk).write_bytes(b"")
    assert [p.name for p in shards.list_shards(tmp_path, "test")] == [shards.shard_name(i) for i in range(3)]
    assert shards.list_shards(tmp_path, "val") == []
    assert [int(shards.read_shard(p).disturb_share.size) for p in shards.list_shards(tmp_path, "test")] == [
        2
    ] * 3


@pytest.mark.parametrize("indent", [1, None])
def test_manifest_round_trip_and_refusals(tmp_path, indent):
    assert shards.read_manifest(tmp_path) == {}
    man = {"format": shards.MANIFEST_FORMAT, "version": 1, "T": 3, "window": {"size": 20, "cell": 1.5}}
    p = shards.write_manifest(tmp_path, man, indent=indent)
    assert p.read_text() == json.dumps(man, indent=indent)
    assert shards.read_manifest(tmp_path) == man
    assert shards.window_spec_from_manifest(man, 16) == WindowSpec(size=16, cell=1.5)
    assert shards.window_spec_from_manifest({}, 20) == WindowSpec(size=20, cell=2.0)
    shards.write_manifest(tmp_path, dict(man, version=2))
    with pytest.raises(ShardFormatError, match=r"manifest\.json: key 'version' is 2"):
        shards.read_manifest(tmp_path)
    shards.write_manifest(tmp_path, dict(man, format="other"))
    with pytest.raises(ShardFormatError, match=r"manifest\.json: key 'format' is 'other'"):
        shards.read_manifest(tmp_path)


def test_the_docstring_tables_and_the_record_match_the_key_specs():
    doc = shards.__doc__
    for spec in (SHARD_KEYS, SIDECAR_KEYS):
        for k, s in spec.items():
            row = re.search(rf"^``{k}``\s+(\S+ \([^)]*\))\s+(.*)$", doc, re.M)
            assert row is not None, k
            assert row.group(1) == s.describe(), k
            assert row.group(2).startswith("optional") == (not s.required), k
    assert [f.name for f in fields(Shard)] == [*SHARD_KEYS, "key_order"]
