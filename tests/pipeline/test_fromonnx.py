"""Weights read back from an exported model (``pipeline.fromonnx``) and fine-tuning from an ``.onnx``."""

from __future__ import annotations

import json

import onnx
import pytest
import torch

from pipeline import data as D
from pipeline.export import export_onnx
from pipeline.fromonnx import config_of, state_from_onnx
from pipeline.train import main
from services.mapper.model import build_model, dummy_inputs
from services.mapper.model_config import make_config

torch.set_num_threads(1)


def _random_model(variant: str = "full"):
    """A lite model with every weight and BatchNorm statistic away from its initial value."""
    torch.manual_seed(3)
    model = build_model(make_config("lite", variant))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    return model.eval()


def _outputs(model, x):
    with torch.no_grad():
        return model(x["image"], x["height_map"], x["known"], x["keypoints"], x["kp_valid"], x["offset_in"])


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    model = _random_model()
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / "m.onnx")
    return model, path


def test_the_weights_of_an_export_rebuild_the_model(exported) -> None:
    model, path = exported
    state, cfg, parity = state_from_onnx(path)
    assert cfg == model.cfg and parity < 1e-4
    rebuilt = build_model(cfg)
    rebuilt.load_state_dict(state)
    rebuilt.eval()
    x = dummy_inputs(cfg, 3, torch.Generator().manual_seed(11))
    for a, b in zip(_outputs(model, x), _outputs(rebuilt, x)):
        assert float((a - b).abs().max()) < 1e-4
    # the BatchNorms that followed a convolution were folded: they come back as identities
    bn = dict(rebuilt.named_modules())["fg.net.0.1"]
    assert torch.all(bn.weight == 1.0) and torch.all(bn.running_mean == 0.0)


def test_an_export_of_other_model_code_is_refused(exported, tmp_path) -> None:
    _, path = exported
    m = onnx.load(str(path))
    for p in m.metadata_props:
        if p.key == "vgf_config":
            p.value = json.dumps(make_config("lite", "fusion").to_dict())
    onnx.save(m, str(tmp_path / "other.onnx"))
    assert config_of(tmp_path / "other.onnx").variant == "fusion"
    with pytest.raises(ValueError, match="initializer|differs"):
        state_from_onnx(tmp_path / "other.onnx")
    plain = onnx.load(str(path))
    del plain.metadata_props[:]
    onnx.save(plain, str(tmp_path / "plain.onnx"))
    with pytest.raises(ValueError, match="vgf_config"):
        state_from_onnx(tmp_path / "plain.onnx")


def test_fine_tuning_an_export_keeps_its_batchnorm_statistics(exported, tmp_path) -> None:
    """--init model.onnx trains with every BatchNorm in eval mode: at lr 0 nothing moves, the folded
    statistics included (a BatchNorm in train mode would update its running mean on the first batch)."""
    _, path = exported
    synth = D.write_synthetic_dataset(tmp_path / "ds", {"train": 1, "val": 1}, n_seq=4, T=4)
    out = tmp_path / "tuned"
    args = ["--data", str(synth), "--out", str(out), "--epochs", "1", "--init", str(path), "--lr", "0"]
    assert main(args + ["--optim", "adam", "--batch-size", "2", "--no-progress", "--max-val-seqs", "1"]) == 0
    assert json.loads((out / "args.json").read_text())["freeze_bn"] is True
    before, _, _ = state_from_onnx(path)
    after = torch.load(out / "final.pt", weights_only=False)["model"]
    assert before.keys() == after.keys()
    moved = [k for k in before if not torch.allclose(before[k].float(), after[k].float(), atol=1e-6)]
    assert moved == []


def test_export_leaves_the_model_in_eval_mode(exported) -> None:
    """torch.onnx.export restores the mode of the module it was given; the wrapper is put in eval mode
    first, so the caller's model is not left in train mode (batch statistics) after an export."""
    model, _ = exported
    assert not any(m.training for m in model.modules())
