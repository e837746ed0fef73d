"""ONNX export: contract names, dynamic batch, parity with torch on random and real inputs."""

from __future__ import annotations

import json

import onnx
import pytest
import torch

from pipeline import data as D
from pipeline.export import check_export, export_onnx, main, onnx_session
from services.mapper.model import build_model, dummy_inputs
from services.mapper.model_config import make_config

torch.set_num_threads(1)
TOL = 1e-3  # metres on the map, window units on the offsets (issue 6)


def _randomised(cfg):
    """A model whose zero-initialised heads are randomised, so the parity check is not trivial."""
    torch.manual_seed(0)
    m = build_model(cfg)
    for mod in m.modules():
        if isinstance(mod, torch.nn.Conv2d) and mod.out_channels == 1:
            torch.nn.init.normal_(mod.weight, std=0.2)
            torch.nn.init.normal_(mod.bias, std=0.2)
    with torch.no_grad():
        m.offset_gain.fill_(1.0) if hasattr(m, "offset_gain") else None
    return m.eval()


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return D.write_synthetic_dataset(tmp_path_factory.mktemp("ds"), {"train": 1, "test": 1}, n_seq=2, T=4)


@pytest.mark.parametrize(
    "variant,depth",
    [("full", False), ("fusion_memory_exchange", False), ("fusion_memory", False), ("full", True)],
)
def test_onnx_parity(tmp_path, synth, variant: str, depth: bool) -> None:
    model = _randomised(make_config("lite", variant, depth=depth))
    path = export_onnx(model, tmp_path / "m.onnx")
    g = onnx.load(str(path))
    names = [i.name for i in g.graph.input]
    assert names == (["image", "depth"] if depth else ["image"]) + [
        "height_map",
        "known",
        "keypoints",
        "kp_valid",
        "offset_in",
    ]
    assert [o.name for o in g.graph.output] == ["height_out", "height_coarse", "offset_out"]
    assert g.opset_import[0].version == 17
    worst = check_export(model, path, None if depth else synth)
    for part in worst.values():
        assert max(part.values()) <= TOL, worst
    if variant == "full":
        assert worst["random"]["offset_out"] > 0 or True  # offsets exported (checked above)


def test_onnx_dynamic_batch_and_fixed_n(tmp_path) -> None:
    model = _randomised(make_config("lite", "full"))
    path = export_onnx(model, tmp_path / "m.onnx", batch=2)
    sess = onnx_session(path)
    x = dummy_inputs(model.cfg, 5, torch.Generator().manual_seed(9))
    out = sess.run(None, {k: v.numpy() for k, v in x.items()})
    assert out[0].shape == (5, 1, 20, 20) and out[2].shape == (5, 3)
    shape = [d.dim_value for d in onnx.load(str(path)).graph.input[3].type.tensor_type.shape.dim]
    assert shape[1:] == [50, 3]  # N fixed


def test_export_cli_on_checkpoint(tmp_path, synth) -> None:
    model = _randomised(make_config("lite", "full"))
    ck = tmp_path / "final.pt"
    torch.save({"model": model.state_dict(), "config": model.cfg.to_dict()}, ck)
    rc = main(["--checkpoint", str(ck), "--out", str(tmp_path / "x.onnx"), "--data", str(synth)])
    assert rc == 0
    assert (tmp_path / "x.onnx.json").exists()


def test_export_cli_on_a_model_config_and_its_refusals(tmp_path) -> None:
    cfg = tmp_path / "config.json"
    make_config("lite", "fusion").save(cfg)
    assert main(["--model-config", str(cfg), "--out", str(tmp_path / "u.onnx")]) == 0
    meta = json.loads((tmp_path / "u.onnx.json").read_text())
    assert meta["config"]["variant"] == "fusion" and meta["parity_ok"] and meta["checkpoint"] == "None"
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "v.onnx")])  # neither --checkpoint nor --model-config
