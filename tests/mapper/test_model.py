"""VGF-Net model: shapes and gradients of every variant, directional distances vs brute force."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.mapper import vg
from services.mapper.model import build_model, count_parameters, dummy_inputs
from services.mapper.model_config import VARIANTS, ModelConfig, make_config

torch.set_num_threads(1)


def _box_map(rng: np.random.Generator, W: int = 20, n: int = 6) -> np.ndarray:
    h = np.zeros((W, W), np.float32)
    for _ in range(n):
        r, c = rng.integers(0, W - 3, 2)
        hh, ww = rng.integers(1, 5, 2)
        h[r : r + hh, c : c + ww] = rng.uniform(5.0, 30.0)
    return h


@pytest.mark.parametrize("variant", VARIANTS)
def test_lite_shapes_and_gradients(variant: str) -> None:
    cfg = make_config("lite", variant)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    x = dummy_inputs(cfg, 2, torch.Generator().manual_seed(1))
    x["keypoints"].requires_grad_(True)
    ho, hc, off = model(**x)
    assert ho.shape == hc.shape == (2, 1, cfg.window, cfg.window)
    assert off.shape == (2, 3)
    assert torch.isfinite(ho).all() and torch.isfinite(off).all()
    ((ho - 7.0).abs().mean() + (hc - 3.0).abs().mean() + off.abs().sum()).backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(float(g.abs().sum()) for g in grads) > 0
    if cfg.uses_vg:
        # offsets are learned without ground truth: the gradient must reach the keypoint positions
        assert float(x["keypoints"].grad[..., :2].abs().sum()) > 0


def test_residual_variants_start_as_identity() -> None:
    """Zero-initialised residual heads: an untrained residual model returns its input map."""
    for variant in ("fusion_memory", "fusion_memory_exchange", "full"):
        cfg = make_config("lite", variant)
        model = build_model(cfg).eval()
        x = dummy_inputs(cfg, 2, torch.Generator().manual_seed(2))
        with torch.no_grad():
            ho, hc, _ = model(**x)
        assert torch.allclose(ho, x["height_map"], atol=1e-5)
        assert torch.allclose(hc, x["height_map"], atol=1e-5)


def test_depth_input_is_one_more_channel() -> None:
    rgb, rgbd = make_config("lite", "full"), make_config("lite", "full", depth=True)
    n_rgb, n_rgbd = count_parameters(build_model(rgb)), count_parameters(build_model(rgbd))
    assert n_rgbd - n_rgb == 9 * rgb.enc_width  # one extra input channel of the first 3x3 conv
    model = build_model(rgbd).train()
    x = dummy_inputs(rgbd, 2, torch.Generator().manual_seed(3))
    ho, _, _ = model(**x)
    assert ho.shape == (2, 1, 20, 20)
    with pytest.raises(ValueError, match="depth"):
        model(**{k: v for k, v in x.items() if k != "depth"})


def test_paper_config_forward_backward_batch1() -> None:
    cfg = make_config("paper", "full")
    model = build_model(cfg).train()
    assert count_parameters(model) > 11_000_000  # ResNet-18 image encoder inside
    x = dummy_inputs(cfg, 1, torch.Generator().manual_seed(4))
    ho, hc, off = model(**x)
    assert ho.shape == (1, 1, 20, 20) and off.shape == (1, 3)
    (ho.mean() + off.sum()).backward()
    assert model.fv.backbone.stem[0].weight.grad.abs().sum() > 0


def test_config_validation_and_roundtrip(tmp_path) -> None:
    with pytest.raises(ValueError, match="variant"):
        make_config("lite", "nope")
    with pytest.raises(ValueError, match="size"):
        ModelConfig(size="huge")
    cfg = make_config("lite", "fusion", depth=True)
    cfg.save(tmp_path / "c.json")
    assert ModelConfig.load(tmp_path / "c.json") == cfg
    assert not cfg.memory and not cfg.uses_vg
    assert make_config("lite", "full").uses_dam and not make_config("lite", "fusion_memory_exchange").uses_dam


def test_ray_distances_match_bruteforce_at_low_temperature() -> None:
    rng = np.random.default_rng(0)
    K, tau, step = 16, 1.0, 0.5
    dmax = 20 * np.sqrt(2.0)
    agree = total = 0
    for _ in range(3):
        h = _box_map(rng)
        uv = rng.uniform(0.0, 20.0, (12, 2))
        ref = vg.ray_distances_bruteforce(h, uv, K, tau, step, dmax)
        soft = vg.ray_distances(
            torch.from_numpy(h)[None, None], torch.from_numpy(uv).float()[None], K, tau, 1e-3, step, dmax
        )[0].numpy()
        agree += int((np.abs(soft - ref) < 1e-2).sum())
        total += ref.size
        # against a 10x finer march: off by at most one coarse step
        fine = vg.ray_distances_bruteforce(h, uv[:4], K, tau, step / 10, dmax)
        assert np.quantile(np.abs(soft[:4] - fine), 0.97) <= step + 1e-6
    assert agree / total >= 0.98, agree / total


def test_ray_distances_simple_cases() -> None:
    h = np.zeros((20, 20), np.float32)
    h[:, 15:] = 10.0  # a wall from column 15 on
    uv = torch.tensor([[[5.5, 10.5], [16.5, 10.5]]])
    d = vg.ray_distances(torch.from_numpy(h)[None, None], uv, 16, 1.0, 1e-3, 0.25, 30.0)[0]
    # east (k=0): the bilinear height passes tau at u = 14.6, i.e. 9.1 cells on: first sample 9.25
    assert float(d[0, 0]) == pytest.approx(9.25, abs=1e-3)
    assert float(d[0, 8]) == pytest.approx(30.0)  # west: nothing until the window edge, no object outside
    assert float(d[1].max()) == pytest.approx(0.0, abs=1e-4)  # on the roof: hit at distance 0


def test_ray_distances_are_differentiable() -> None:
    h = torch.from_numpy(_box_map(np.random.default_rng(1)))[None, None].requires_grad_(True)
    uv = (torch.rand(1, 10, 2, generator=torch.Generator().manual_seed(0)) * 20).requires_grad_(True)
    d = vg.ray_distances(h, uv, 16, 1.0, 0.5, 0.5, 28.0)
    d.sum().backward()
    assert float(uv.grad.abs().sum()) > 0 and float(h.grad.abs().sum()) > 0


def test_direction_weights_and_propagation_maps() -> None:
    d = torch.tensor([[[1.0, 1.0, 5.0, 1.0]]])
    w = vg.direction_weights(d, 1.0)
    assert w.shape == (1, 1, 4) and float(w.max()) <= 1.0
    assert float(w[0, 0, 2]) < float(w[0, 0, 0])  # the odd direction out gets less weight
    uv = torch.tensor([[[10.0, 10.0]]])
    dist = torch.full((1, 1, 4), 3.0)
    a = vg.propagation_maps(uv, dist, 20, 20, 4.0, 0.5, 0.25, 1.0)[0, 0]  # (K, H, W)
    # direction 0 points to +u (columns): cell (row 9, col 12) is 2.5 cells along it, within reach
    assert float(a[0, 9, 12]) > 0.5 and float(a[2, 9, 12]) < 0.1
    assert float(a[0, 9, 17]) < 0.05  # beyond the hit distance
