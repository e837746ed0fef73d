"""Weights back out of an exported VGF-Net: fine-tune a shipped ``.onnx`` model without its checkpoint.

The exporter (:func:`pipeline.export.export_onnx`) folds every BatchNorm that follows a convolution into
that convolution's weight and bias, so the ONNX file holds no BatchNorm statistics for them. The folded
model is an exact re-parametrisation in eval mode: convolution weight = the folded weight, BatchNorm with
``gamma = 1``, ``running_mean = 0``, ``running_var = 1 - eps`` (so ``sqrt(var + eps) = 1``) and
``beta`` = the folded bias (or the convolution's own bias where it has one and BatchNorm ``beta = 0``).

:func:`state_from_onnx` finds which initializer belongs to which parameter without trusting the
exporter's generated names: it exports the same architecture with random weights and identity
BatchNorms, where every folded initializer equals its parameter exactly (or its transpose, for a
``Linear`` exported as ``MatMul``), and matches values. The result is checked against onnxruntime on
random inputs of the contract shapes before it is returned.

Fine-tuning such a model keeps its BatchNorm layers in eval mode (``vgf-train --init model.onnx`` does
so; :func:`pipeline.train.train_mode`): their statistics were folded away and cannot be re-estimated
from a batch.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from pipeline.export import compare, export_onnx, onnx_session
from services.mapper.model import build_model, dummy_inputs
from services.mapper.model_config import ModelConfig

WRAPPER = "model."
"""Prefix of the parameters named in the ONNX graph (:class:`pipeline.export.OnnxWrapper` holds the model
as ``model``)."""

PARITY_TOL = 1e-3
"""Largest |torch - onnxruntime| accepted on any output after the weights are read back (metres / window
units); the exporter's own check uses the same tolerance."""


def config_of(path: str | Path) -> ModelConfig:
    """The model config stored in an exported model's metadata (key ``vgf_config``)."""
    m = onnx.load(str(path), load_external_data=False)
    for p in m.metadata_props:
        if p.key == "vgf_config":
            return ModelConfig.from_dict(json.loads(p.value))
    raise ValueError(f"{path}: no vgf_config in the ONNX metadata (not exported by vgf-export)")


def _read(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """``(initializers by name, Conv weight initializer -> its bias initializer)``."""
    m = onnx.load(str(path))
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    conv_bias = {n.input[1]: n.input[2] for n in m.graph.node if n.op_type == "Conv" and len(n.input) > 2}
    return inits, conv_bias


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal up to the float32 rounding of a fold by an identity BatchNorm (``1 / sqrt(var + eps)``)."""
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=1e-5, atol=1e-8))


def _bn_pairs(model: nn.Module) -> dict[str, str]:
    """Convolution parameter prefix -> the BatchNorm that directly follows it in its container (the
    ``conv_bn`` / ResNet layouts of :mod:`services.mapper.model`: ``Sequential(conv, bn, ...)``,
    ``convN`` + ``bnN``, ``down = Sequential(conv, bn)``)."""
    pairs = {}
    for name, mod in model.named_modules():
        kids = list(mod.named_children())
        for (a, ma), (b, mb) in zip(kids, kids[1:]):
            if isinstance(ma, nn.Conv2d) and isinstance(mb, nn.BatchNorm2d):
                pairs[f"{name}.{a}".lstrip(".")] = f"{name}.{b}".lstrip(".")
        for a, ma in kids:
            if isinstance(ma, nn.Conv2d) and a.startswith("conv"):
                bn = dict(kids).get("bn" + a[4:])
                if isinstance(bn, nn.BatchNorm2d):
                    pairs[f"{name}.{a}".lstrip(".")] = f"{name}.bn{a[4:]}".lstrip(".")
    return pairs


def _identity_bn(bn: nn.BatchNorm2d, beta: torch.Tensor | None = None) -> None:
    with torch.no_grad():
        bn.weight.fill_(1.0)
        bn.bias.copy_(beta if beta is not None else torch.zeros_like(bn.bias))
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)


def state_from_onnx(path: str | Path, tol: float = PARITY_TOL) -> tuple[dict, ModelConfig, float]:
    """The ``state_dict`` and model config of the VGF-Net exported at ``path``, and the largest
    |torch - onnxruntime| difference of the rebuilt model on random contract inputs.

    Raises:
        ValueError: the file is not a vgf-export model, an initializer matches no parameter (the model
            code changed since the export), or the rebuilt model disagrees with onnxruntime by more
            than ``tol``.
    """
    cfg = config_of(path)
    got, _ = _read(path)
    torch.manual_seed(0)
    probe = build_model(cfg).eval()
    with torch.no_grad():  # distinct values everywhere (residual heads start at zero)
        for v in probe.parameters():
            v.normal_()
    modules = dict(probe.named_modules())
    pairs = _bn_pairs(probe)
    for bn in pairs.values():
        _identity_bn(modules[bn])
    with tempfile.TemporaryDirectory() as tmp:
        ref, conv_bias = _read(export_onnx(probe, Path(tmp) / "probe.onnx"))
    params = {k: v.detach().numpy() for k, v in probe.state_dict().items()}
    state = {k: v.clone() for k, v in probe.state_dict().items()}
    taken: set[str] = set()
    folded_into: dict[str, str] = {}  # parameter -> the initializer holding it

    def find(value: np.ndarray) -> tuple[str, bool] | None:
        """The parameter whose probe value ``value`` is (or its transpose)."""
        for k, p in params.items():
            if k in taken or p.size != value.size or p.size < 2 or not k.endswith("weight"):
                continue
            if _same(p, value):
                return k, False
            if p.ndim == 2 and _same(p.T, value):
                return k, True
        return None

    for name, value in ref.items():
        if name not in got or got[name].shape != value.shape:
            raise ValueError(
                f"{path}: initializer {name} differs from this code's export (the model changed)"
            )
        own = name.removeprefix(WRAPPER)
        if own in params:
            state[own] = torch.from_numpy(np.array(got[name]))
            taken.add(own)
            continue
        if name in conv_bias.values() or value.size < 2:
            continue  # a folded bias (below) or a scalar constant of the graph
        hit = find(value)
        if hit is None:
            raise ValueError(f"{path}: initializer {name} matches no parameter (the model code changed)")
        k, transposed = hit
        state[k] = torch.from_numpy(np.array(got[name].T if transposed else got[name]))
        taken.add(k)
        folded_into[k] = name
    for conv, bn in pairs.items():
        if WRAPPER + bn + ".running_mean" in ref:
            continue  # kept as a BatchNorm in the graph: read by name above
        wname = folded_into.get(conv + ".weight")
        if wname is None or wname not in conv_bias:
            raise ValueError(f"{path}: no folded convolution for {conv}")
        bias = torch.from_numpy(np.array(got[conv_bias[wname]]))
        beta = bias
        if conv + ".bias" in state:
            state[conv + ".bias"] = bias
            beta = torch.zeros_like(bias)
        state[bn + ".weight"] = torch.ones_like(bias)
        state[bn + ".bias"] = beta
        state[bn + ".running_mean"] = torch.zeros_like(bias)
        state[bn + ".running_var"] = torch.full_like(bias, 1.0 - modules[bn].eps)
    model = build_model(cfg)
    model.load_state_dict(state)
    sess = onnx_session(path)
    diff = max(
        max(compare(model, sess, dummy_inputs(cfg, 2, torch.Generator().manual_seed(s))).values())
        for s in (1, 2)
    )
    if not diff <= tol:
        raise ValueError(f"{path}: the rebuilt torch model differs from onnxruntime by {diff:.2e} (> {tol})")
    return state, cfg, float(diff)
