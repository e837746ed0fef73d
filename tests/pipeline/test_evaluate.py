"""Evaluation: Table 2 rows for models and baselines, the non-learned fusion, re-disturbed priors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from common.window import WindowSpec
from pipeline import data as D
from pipeline.evaluate import disturb_grid, keypoint_raster, main, redisturb_sequence
from pipeline.export import export_onnx
from services.mapper.model import build_model
from services.mapper.model_config import make_config
from tests.conftest import ROOT

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return D.write_synthetic_dataset(tmp_path_factory.mktemp("ds"), {"test": 1}, n_seq=3, T=3)


def test_keypoint_raster_median_per_cell() -> None:
    prior = np.zeros((1, 1, 4, 4), np.float32)
    kp = np.array(
        [[[0.5, 0.5, 10.0], [0.7, 0.2, 12.0], [0.1, 0.9, 30.0], [3.5, 2.5, -3.0], [9.0, 9.0, 50.0]]],
        np.float32,
    )
    valid = np.ones((1, 5), np.float32)
    out = keypoint_raster(prior, kp, valid)
    assert float(out[0, 0, 0, 0]) == 12.0  # median of 10, 12, 30
    assert float(out[0, 0, 2, 3]) == 0.0  # below ground clipped
    assert float(out.sum()) == 12.0  # the keypoint outside the window is ignored
    valid[0, :3] = 0.0
    assert float(keypoint_raster(prior, kp, valid)[0, 0, 0, 0]) == 0.0


def test_disturb_grid_reaches_share() -> None:
    rng = np.random.default_rng(0)
    h = np.zeros((60, 60), np.float32)
    h[10:20, 10:25] = 30.0
    h[35:50, 30:40] = 15.0
    for share in (0.1, 0.4, 0.8):
        out = disturb_grid(h, share, np.random.default_rng(1), px=2)
        got = float((np.abs(out - h) > 1.0).mean())
        assert share <= got <= share + 0.15, (share, got)
    assert np.array_equal(disturb_grid(h, 0.0, rng), h)


def test_redisturb_fallback_is_consistent_at_zero(synth) -> None:
    with np.load(D.list_shards(synth, "test")[0]) as z:
        shard = {k: z[k] for k in ("drone_pose", "gt_window")}
    pri = redisturb_sequence(shard, 0, 0.0, 0, WindowSpec(20, 2.0))
    assert pri.shape == shard["gt_window"][0].shape
    # pasting rotated windows and cutting them again moves edges by at most a cell here and there
    assert np.mean(np.abs(pri - shard["gt_window"][0]) <= 1.0) > 0.9
    pri40 = redisturb_sequence(shard, 0, 0.4, 0, WindowSpec(20, 2.0))
    assert np.mean(np.abs(pri40 - shard["gt_window"][0]) > 1.0) > 0.2


def test_eval_cli_table_json_and_sensitivity(synth, tmp_path) -> None:
    torch.manual_seed(0)
    model = build_model(make_config("lite", "full"))
    ck = tmp_path / "full.pt"
    torch.save({"model": model.state_dict(), "config": model.cfg.to_dict()}, ck)
    onnx_path = export_onnx(model, tmp_path / "full.onnx")
    out = tmp_path / "eval"
    rc = main(
        [
            "--data",
            str(synth),
            "--model",
            f"full={ck}",
            "--onnx",
            f"onnx={onnx_path}",
            "--out",
            str(out),
            "--json",
            str(out / "t.json"),
            "--sensitivity",
            "--shares",
            "0,0.4",
            "--sens-seqs",
            "2",
        ]
    )
    assert rc == 0
    doc = json.loads((out / "t.json").read_text())
    rows = doc["rows"]
    assert {r["method"] for r in rows} == {"full", "onnx", "prior", "kp-raster"}
    assert all({"method", "style", "samples"} <= set(r) for r in rows)
    by = {(r["method"], r["style"]): r for r in rows}
    n_cells = 3 * 3 * 400
    assert by[("prior", "all")]["samples"] == n_cells and by[("prior", "all")]["moments"] == 9
    assert by[("onnx", "all")]["l1_m"] == pytest.approx(by[("full", "all")]["l1_m"], abs=1e-3)
    assert (
        0.0
        <= by[("prior", "all")]["acc_3m"]
        <= by[("prior", "all")]["acc_5m"]
        <= by[("prior", "all")]["acc_10m"]
    )
    # the prior keeps every cell it had right; a model keeps at most its own within-3 m cells of them
    assert by[("prior", "all")]["kept_3m"] == 1.0
    assert 0.0 <= by[("full", "all")]["kept_3m"] <= 1.0
    assert by[("onnx", "all")]["kept_3m"] == pytest.approx(by[("full", "all")]["kept_3m"], abs=2e-3)
    assert doc["config"]["kp_source"] == ["slam"]
    sens = doc["config"]["sensitivity"]
    assert sens["disturber"] == "mapper-fallback"  # synthetic styles: the simulator cannot regenerate them
    prior_l1 = {r["share"]: r["l1_m"] for r in sens["rows"] if r["method"] == "prior"}
    assert prior_l1[0.4] > prior_l1[0.0]
    assert (out / "sensitivity.png").stat().st_size > 1000 and (out / "table2.md").exists()


NO_TORCH = """
import sys
sys.modules["torch"] = None  # `import torch` raises ImportError, like the runtime-only install
sys.modules["onnx"] = None  # onnx is the train extra too
from pipeline.evaluate import main
sys.exit(main(sys.argv[1:]))
"""


def test_onnx_evaluation_needs_no_torch(synth, tmp_path) -> None:
    """``vgf-eval --onnx`` in a process where torch (and onnx) cannot be imported gives the same rows."""
    torch.manual_seed(1)
    onnx_path = export_onnx(build_model(make_config("lite", "full")), tmp_path / "m.onnx")
    rows = {}
    for how in ("no-torch", "in-process"):
        out = tmp_path / how
        argv = [
            "--data",
            str(synth),
            "--onnx",
            f"m={onnx_path}",
            "--out",
            str(out),
            "--json",
            str(out / "t.json"),
        ]
        if how == "no-torch":
            p = subprocess.run(
                [sys.executable, "-c", NO_TORCH, *argv], cwd=ROOT, capture_output=True, text=True, timeout=300
            )
            assert p.returncode == 0, p.stderr[-3000:]
        else:
            assert main(argv) == 0
        doc = json.loads((out / "t.json").read_text())
        rows[how] = {(r["method"], r["style"]): r for r in doc["rows"]}
    got, want = rows["no-torch"], rows["in-process"]
    assert set(got) == set(want) and ("m", "all") in got
    assert got[("m", "all")]["samples"] == 3 * 3 * 400  # 3 sequences x 3 moments x 20 x 20 cells
    for k, r in want.items():
        assert got[k]["l1_m"] == pytest.approx(r["l1_m"], abs=1e-6)
        assert got[k]["acc_3m"] == pytest.approx(r["acc_3m"], abs=1e-9)


SHIPPED = Path(__file__).resolve().parents[2] / "models" / "vgfnet_lite.onnx"


@pytest.fixture(scope="module")
def held_out_set(tmp_path_factory) -> Path:
    """A small fixed test set made on the spot: one sequence of each held-out style, SLAM keypoints added.

    Built with the same commands a user runs (``vgf-sim dataset`` then ``vgf-annotate``), on
    smaller cities so that it takes seconds.
    """
    from pipeline.annotate import main as annotate_main
    from pipeline.cli import main as sim_main

    root = tmp_path_factory.mktemp("heldout") / "ds"
    rc = sim_main(
        [
            "dataset",
            "--out",
            str(root),
            "--train-seqs",
            "0",
            "--val-seqs",
            "0",
            "--test-seqs",
            "3",
            "--seqs-per-shard",
            "1",
            "--size-m",
            "512",
            "--test-disturb",
            "0.3",
            "--workers",
            "1",
            "--seed",
            "7",
            "--no-progress",
        ]
    )
    assert rc in (0, None)
    assert annotate_main([str(root), "--splits", "test"]) in (0, None)
    assert len(list((root / "test").glob("*.kp.npz"))) == 3
    return root


@pytest.mark.skipif(not SHIPPED.exists(), reason="needs the shipped model models/vgfnet_lite.onnx")
def test_shipped_model_beats_the_prior_on_a_small_test_set(held_out_set: Path) -> None:
    from pipeline.evaluate import evaluate

    rows, cfg = evaluate(
        str(held_out_set), [("shipped", str(SHIPPED), "onnx")], keypoints="slam", batch_size=4
    )
    by = {(r["method"], r["style"]): r for r in rows}
    shipped, prior = by[("shipped", "all")], by[("prior", "all")]
    assert shipped["sequences"] == prior["sequences"] == 3
    # On the full test split (90 sequences) the shipped model's L1 is 0.45 of the prior's; on three
    # sequences, ask for a clear margin, not the full one.
    assert shipped["l1_m"] < 0.8 * prior["l1_m"], (shipped, prior)
    assert shipped["acc_10m"] > prior["acc_10m"]
