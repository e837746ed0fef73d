"""Inference backends: onnxruntime and torch give the same outputs over the contract's names."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.mapper.backends import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    Backend,
    BackendError,
    OrtBackend,
    TorchBackend,
    dummy_inputs,
    load_backend,
)

torch.set_num_threads(1)

N, W = 12, 20
TOL_M = 1e-3  # the parity bound, metres


class TinyContractNet(torch.nn.Module):
    """A small model with the contract's inputs and outputs (stands in for VGF-Net)."""

    def __init__(self, n: int = N, w: int = W, depth: bool = False) -> None:
        super().__init__()
        self.n, self.w, self.use_depth = n, w, depth
        self.img = torch.nn.Sequential(torch.nn.AvgPool2d(8), torch.nn.Conv2d(3 + depth, 4, 3, padding=1))
        self.map = torch.nn.Conv2d(2 + 4, 1, 3, padding=1)
        self.kp = torch.nn.Linear(3, 3)

    def forward(self, image, height_map, known, keypoints, kp_valid, offset_in, depth=None):
        x = image if depth is None else torch.cat([image, depth / 100.0], dim=1)
        f = torch.nn.functional.interpolate(self.img(x), size=(self.w, self.w), mode="bilinear")
        coarse = height_map + self.map(torch.cat([height_map / 20.0, known, f], dim=1))
        kp_mean = (keypoints * kp_valid[..., None]).sum(1) / kp_valid.sum(1, keepdim=True).clamp(min=1)
        out = coarse + 0.01 * kp_mean[:, 2, None, None, None]
        return {"height_out": out, "height_coarse": coarse, "offset_out": self.kp(kp_mean) + offset_in}


def _export(module: torch.nn.Module, path, depth: bool = False) -> None:
    names = [n for n in INPUT_NAMES if n != "depth" or depth]
    ins = dummy_inputs(module.n, module.w, depth=depth)
    args = tuple(torch.from_numpy(ins[n]) for n in names)

    class Wrap(torch.nn.Module):  # ONNX export wants positional inputs and a tuple of outputs
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, *a):
            o = self.m(**dict(zip(names, a)))
            return tuple(o[n] for n in OUTPUT_NAMES)

    torch.onnx.export(
        Wrap(module).eval(),
        args,
        str(path),
        input_names=names,
        output_names=list(OUTPUT_NAMES),
        dynamic_axes={n: {0: "batch"} for n in [*names, *OUTPUT_NAMES]},
        opset_version=17,
        dynamo=False,
    )


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    torch.manual_seed(0)
    m = TinyContractNet().eval()
    path = tmp_path_factory.mktemp("onnx") / "tiny.onnx"
    _export(m, path)
    return m, path


def test_ort_reads_contract_facts_from_the_file(tiny):
    _, path = tiny
    b = OrtBackend(path, threads=1)
    assert b.kind == "ort"
    assert b.n_keypoints == N and b.window == W
    assert not b.uses_depth
    assert "depth" not in b.input_names


@pytest.mark.parametrize("batch", [1, 3])
def test_ort_matches_torch_within_1mm(tiny, batch):
    m, path = tiny
    ort_b, torch_b = OrtBackend(path), TorchBackend(m)
    for seed in range(3):
        x = dummy_inputs(N, W, batch=batch, seed=seed)
        a, b = ort_b.step(x), torch_b.step(x)
        for name in OUTPUT_NAMES:
            assert a[name].shape == b[name].shape
            assert a[name].dtype == np.float32
            assert np.max(np.abs(a[name] - b[name])) <= TOL_M, name
    assert a["height_out"].shape == (batch, 1, W, W)
    assert a["offset_out"].shape == (batch, 3)


def test_depth_model_takes_depth_and_matches(tmp_path):
    torch.manual_seed(1)
    m = TinyContractNet(depth=True).eval()
    _export(m, tmp_path / "d.onnx", depth=True)
    o, t = OrtBackend(tmp_path / "d.onnx"), TorchBackend(m, use_depth=True)
    assert o.uses_depth and t.uses_depth
    x = dummy_inputs(N, W, depth=True)
    a, b = o.step(x), t.step(x)
    assert np.max(np.abs(a["height_out"] - b["height_out"])) <= TOL_M
    del x["depth"]
    with pytest.raises(BackendError, match="depth"):
        o.step(x)


def test_missing_input_names_the_input(tiny):
    _, path = tiny
    x = dummy_inputs(N, W)
    del x["kp_valid"]
    with pytest.raises(BackendError, match="kp_valid"):
        OrtBackend(path).step(x)


def test_torch_backend_accepts_tuple_outputs():
    class TupleNet(TinyContractNet):
        def forward(self, *a, **k):
            o = super().forward(*a, **k)
            return tuple(o[n] for n in OUTPUT_NAMES)

    out = TorchBackend(TupleNet().eval()).step(dummy_inputs(N, W))
    assert set(out) == set(OUTPUT_NAMES)


def test_load_backend_picks_ort_by_default_and_torch_when_asked(tiny):
    m, path = tiny
    assert load_backend("auto", onnx_path=path, checkpoint=m).kind == "ort"
    assert load_backend("torch", onnx_path=path, checkpoint=m).kind == "torch"
    assert load_backend("auto", checkpoint=m).kind == "torch"


def test_load_backend_falls_back_to_torch_without_onnxruntime(tiny, monkeypatch):
    import services.mapper.backends as be

    m, path = tiny
    monkeypatch.setattr(be, "ort_available", lambda: False)
    assert be.load_backend("auto", onnx_path=path, checkpoint=m).kind == "torch"
    with pytest.raises(BackendError, match="onnxruntime"):
        be.load_backend("auto", onnx_path=path)


def test_load_backend_rejects_bad_requests(tmp_path):
    with pytest.raises(ValueError, match="kind"):
        load_backend("tensorrt")
    with pytest.raises(BackendError, match="no model"):
        load_backend("auto")
    with pytest.raises(BackendError, match="not found"):
        load_backend("ort", onnx_path=tmp_path / "missing.onnx")
    with pytest.raises(ValueError, match="threads"):
        OrtBackend(tmp_path / "missing.onnx", threads=0)


def test_backend_is_a_context_manager(tiny):
    _, path = tiny
    with OrtBackend(path) as b:
        assert isinstance(b, Backend)
        assert b.describe()["kind"] == "ort"


@pytest.fixture(scope="module")
def real_lite(tmp_path_factory):
    model_mod = pytest.importorskip("services.mapper.model")
    export_mod = pytest.importorskip("pipeline.export")
    from services.mapper.model_config import make_config

    torch.manual_seed(0)
    m = model_mod.build_model(make_config("lite")).eval()
    path = tmp_path_factory.mktemp("real") / "lite.onnx"
    export_mod.export_onnx(m, path)
    return m, path


def test_real_lite_model_ort_matches_torch(real_lite):
    m, path = real_lite
    o, t = OrtBackend(path), TorchBackend(m)
    assert o.n_keypoints == t.n_keypoints == m.cfg.n_keypoints
    assert o.window == t.window == m.cfg.window
    assert o.input_names == t.input_names
    for seed in range(2):
        x = dummy_inputs(m.cfg.n_keypoints, m.cfg.window, batch=2, seed=seed)
        a, b = o.step(x), t.step(x)
        for name in OUTPUT_NAMES:
            assert np.max(np.abs(a[name] - b[name])) <= TOL_M, name


def test_real_lite_model_through_a_mapping_moment(real_lite):
    """The whole moment (cut, model, write-back) gives the same map with either engine."""
    from common.window import WindowSpec
    from services.mapper.fusion import Fuser, FusionParams
    from services.mapper.gridmap import GridMap

    m, path = real_lite
    rng = np.random.default_rng(3)
    prior = rng.uniform(0, 30, (60, 60)).astype(np.float32)
    prior[rng.uniform(size=prior.shape) < 0.3] = np.nan
    img = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    kp = np.c_[rng.uniform(50, 80, (30, 2)), rng.uniform(0, 30, 30)]
    maps = []
    for backend in (OrtBackend(path), TorchBackend(m)):
        f = Fuser(GridMap.from_prior(prior, (0.0, 0.0), 2.0), FusionParams(window=WindowSpec(20, 2.0)), 50)
        for s in range(3):
            f.step(backend, (40.0 + 2 * s, 60.0, 0.1 * s), img, kp)
        maps.append(f.map)
    np.testing.assert_allclose(maps[0].heights, maps[1].heights, atol=TOL_M, equal_nan=True)


def test_torch_backend_loads_a_training_checkpoint(real_lite, tmp_path):
    m, _ = real_lite
    path = tmp_path / "ck.pt"
    torch.save({"model": m.state_dict(), "config": m.cfg.to_dict()}, path)
    b = load_backend("torch", checkpoint=path)
    assert (b.n_keypoints, b.window, b.uses_depth) == (m.cfg.n_keypoints, m.cfg.window, m.cfg.depth)
    x = dummy_inputs(m.cfg.n_keypoints, m.cfg.window)
    np.testing.assert_allclose(b.step(x)["height_out"], TorchBackend(m).step(x)["height_out"], atol=1e-6)


def test_torch_backend_refuses_a_file_that_is_no_checkpoint(tmp_path):
    with pytest.raises(BackendError, match="not found"):
        TorchBackend(tmp_path / "missing.pt")
    torch.save({"weights": {}}, tmp_path / "other.pt")
    with pytest.raises(BackendError, match="not a vgf-train checkpoint"):
        TorchBackend(tmp_path / "other.pt")
