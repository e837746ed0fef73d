"""Which model file the learned Table 3 methods fly by default (``pipeline.methods.find_model``)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from pipeline.methods import DEFAULT_MODELS, find_model

MODELS = Path(__file__).resolve().parents[2] / "models"


@pytest.mark.skipif(not (MODELS / "vgfnet_lite.onnx").exists(), reason="needs the shipped models")
def test_the_default_model_by_name_wins_over_a_newer_one(tmp_path) -> None:
    shutil.copy(MODELS / "vgfnet_lite.onnx", tmp_path / "vgfnet_lite.onnx")
    shutil.copy(MODELS / "vgfnet_lite.onnx", tmp_path / "other.onnx")
    os.utime(tmp_path / "vgfnet_lite.onnx", (1_000_000, 1_000_000))  # older than other.onnx
    assert find_model(tmp_path) == tmp_path / DEFAULT_MODELS[False]
    (tmp_path / "vgfnet_lite.onnx").unlink()
    assert find_model(tmp_path) == tmp_path / "other.onnx"  # without it: the newest RGB model
    assert find_model(tmp_path, depth=True) is None  # no RGB-D model there
    shutil.copy(MODELS / "vgfnet_lite_rgbd.onnx", tmp_path / "mine_rgbd.onnx")
    assert find_model(tmp_path, depth=True) == tmp_path / "mine_rgbd.onnx"
    assert find_model(tmp_path / "missing") is None
