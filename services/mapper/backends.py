"""Inference backends for VGF-Net: onnxruntime (the default) and torch (the fallback).

Both run the model over the contract's names (docs/CONTRACTS.md, "VGF-Net model inputs and outputs")
on a batch of B mapping moments: B = 1 is one drone's moment, B > 1 several drones' moments in one
call (:func:`services.mapper.fusion.step_batch`; the exported model's batch dimension is dynamic):

* inputs: ``image`` float32 (B, 3, 224, 224) RGB in [0, 1], ``depth`` float32 (B, 1, 224, 224) metres
  (RGB-D models only), ``height_map`` float32 (B, 1, W, W) metres with unknown cells 0, ``known``
  float32 (B, 1, W, W), ``keypoints`` float32 (B, N, 3) window (u, v, h), ``kp_valid`` float32 (B, N),
  ``offset_in`` float32 (B, 3).
* outputs: ``height_out`` float32 (B, 1, W, W) M^r_{t+1} metres, ``height_coarse`` float32
  (B, 1, W, W) M^c_t, ``offset_out`` float32 (B, 3).

:func:`load_backend` picks one: ``"ort"``, ``"torch"`` or ``"auto"`` (onnxruntime when it imports
and an ONNX file is given, else torch).
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from services.mapper.model_config import ModelConfig

log = logging.getLogger(__name__)

INPUT_NAMES: tuple[str, ...] = (
    "image",
    "depth",
    "height_map",
    "known",
    "keypoints",
    "kp_valid",
    "offset_in",
)
"""Every input name of the contract, in the contract's order (``depth`` only in RGB-D models)."""

OUTPUT_NAMES: tuple[str, ...] = ("height_out", "height_coarse", "offset_out")
"""Every output name of the contract, in the contract's order."""

IMAGE_SIZE = 224
"""Side of the square model image, pixels (contract)."""


class BackendError(RuntimeError):
    """A backend could not be built or a step failed its input/output checks."""


class Backend(abc.ABC):
    """One VGF-Net inference engine.

    Attributes (set by subclasses):
        kind: ``"ort"`` or ``"torch"``.
        input_names: the contract inputs this model takes (``depth`` only for RGB-D models).
        n_keypoints: N, the fixed keypoint count, or ``None`` when the model accepts any.
        window: W, the window side in cells, or ``None`` when the model accepts any.
    """

    kind: str = "?"
    input_names: tuple[str, ...] = tuple(n for n in INPUT_NAMES if n != "depth")
    n_keypoints: int | None = None
    window: int | None = None

    @property
    def uses_depth(self) -> bool:
        return "depth" in self.input_names

    @abc.abstractmethod
    def _run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run the model on checked float32 inputs; return the outputs by contract name."""

    def step(self, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """One forward pass.

        Args:
            inputs: contract name -> array (see the module docstring). Extra names are ignored;
                ``depth`` may be left out for RGB models.

        Returns:
            ``{"height_out", "height_coarse", "offset_out"}`` as float32 numpy arrays.
        """
        feed: dict[str, np.ndarray] = {}
        for name in self.input_names:
            if name not in inputs:
                raise BackendError(f"missing model input {name!r} (model takes {list(self.input_names)})")
            feed[name] = np.ascontiguousarray(inputs[name], dtype=np.float32)
        out = self._run(feed)
        missing = [n for n in OUTPUT_NAMES if n not in out]
        if missing:
            raise BackendError(f"model did not produce {missing}")
        return {n: np.asarray(out[n], dtype=np.float32) for n in OUTPUT_NAMES}

    def close(self) -> None:  # noqa: B027 - optional hook, most engines need nothing
        """Release the engine (idempotent)."""

    def __enter__(self) -> Backend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def describe(self) -> dict[str, Any]:
        """Plain facts for status messages and logs."""
        return {"kind": self.kind, "inputs": list(self.input_names), "n": self.n_keypoints, "w": self.window}


def _static_dim(dim: Any) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


class OrtBackend(Backend):
    """onnxruntime on the CPU.

    Args:
        onnx_path: the exported model (``pipeline.export``): fixed N and K, dynamic batch.
        threads: intra-op threads (1 keeps one mapper from starving the other services on 2 cores).
        providers: onnxruntime execution providers; default ``["CPUExecutionProvider"]``.
        spin: let idle pool threads spin-wait for work (onnxruntime's default). Off here: on a machine
            shared with other services the spinning threads steal the CPU the model needs (measured
            on 2 cores: lite model 2 threads, p50 79 ms spinning, 51 ms not, under load).
    """

    kind = "ort"

    def __init__(
        self,
        onnx_path: str | Path,
        threads: int = 1,
        providers: list[str] | None = None,
        spin: bool = False,
    ) -> None:
        try:
            import onnxruntime as ort  # deferred: where it does not install, torch is the fallback
        except ImportError as e:  # pragma: no cover - exercised only where onnxruntime is missing
            raise BackendError("onnxruntime is not installed") from e
        if not isinstance(threads, int) or threads < 1:
            raise ValueError(f"OrtBackend threads must be an int >= 1, got {threads!r}")
        path = Path(onnx_path)
        if not path.is_file():
            raise BackendError(f"ONNX model not found: {path}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        self.path = path
        self.threads = threads
        self._sess = ort.InferenceSession(
            str(path), sess_options=so, providers=providers or ["CPUExecutionProvider"]
        )
        ins = {i.name: i for i in self._sess.get_inputs()}
        unknown = [n for n in ins if n not in INPUT_NAMES]
        if unknown:
            raise BackendError(f"{path}: inputs {unknown} are not contract names {list(INPUT_NAMES)}")
        self.input_names = tuple(n for n in INPUT_NAMES if n in ins)
        outs = [o.name for o in self._sess.get_outputs()]
        missing = [n for n in OUTPUT_NAMES if n not in outs]
        if missing:
            raise BackendError(f"{path}: outputs {missing} missing (has {outs})")
        self._out_names = list(OUTPUT_NAMES)
        self.n_keypoints = _static_dim(ins["keypoints"].shape[1]) if "keypoints" in ins else None
        self.window = _static_dim(ins["height_map"].shape[-1]) if "height_map" in ins else None

    def _run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        try:
            res = self._sess.run(self._out_names, inputs)
        except Exception as e:  # onnxruntime's errors (Fail, InvalidArgument, ...) are bare Exceptions
            raise BackendError(f"onnxruntime: {e}") from e
        return dict(zip(self._out_names, res))

    def close(self) -> None:
        self._sess = None  # type: ignore[assignment]

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "path": str(self.path), "threads": self.threads}


class TorchBackend(Backend):
    """torch on the CPU, the fallback.

    Args:
        model: a VGF-Net checkpoint path (``vgf-train``'s ``final.pt``: N, W and depth come from the
            config it carries), a ``VGFNet`` (the same from its ``cfg``), or any other
            ``torch.nn.Module`` whose ``forward`` takes the contract inputs as keyword arguments and
            returns the outputs as a dict (or a tuple in the contract's order).
        threads: ``torch.set_num_threads`` value (process-wide in torch!), or ``None`` to leave it.
        use_depth: override for whether the model takes ``depth`` (default: the model config's
            ``depth``; False for a module without one).
        n_keypoints: override for N (default: the model config's; None for a module without one).
        window: override for W (default: the model config's; None for a module without one).
    """

    kind = "torch"

    def __init__(
        self,
        model: str | Path | Any,
        threads: int | None = None,
        use_depth: bool | None = None,
        n_keypoints: int | None = None,
        window: int | None = None,
    ) -> None:
        try:
            # deferred: torch (and services.mapper.model, which is torch) is the optional `train`
            # extra; an onnxruntime-only mapper imports this module without it
            import torch  # deferred: the optional train extra (above)

            from services.mapper.model import VGFNet, load_model  # deferred: it is torch (above)
        except ImportError as e:  # pragma: no cover
            raise BackendError("torch is not installed") from e
        self._torch = torch
        if threads is not None:
            if not isinstance(threads, int) or threads < 1:
                raise ValueError(f"TorchBackend threads must be an int >= 1, got {threads!r}")
            torch.set_num_threads(threads)
        self.threads = threads
        cfg: ModelConfig | None = None
        if isinstance(model, (str, Path)):
            self.path: Path | None = Path(model)
            try:
                model, cfg = load_model(self.path)
            except (OSError, ValueError) as e:
                raise BackendError(f"cannot load {self.path}: {e}") from e
        else:
            self.path = None
            if isinstance(model, VGFNet):
                cfg = model.cfg
        if not isinstance(model, torch.nn.Module):
            raise BackendError(
                f"TorchBackend needs a torch.nn.Module or a checkpoint path, got {type(model)}"
            )
        self.module = model.eval()
        self.n_keypoints = n_keypoints if n_keypoints is not None else (cfg.n_keypoints if cfg else None)
        self.window = window if window is not None else (cfg.window if cfg else None)
        if use_depth is None:
            use_depth = cfg.depth if cfg else False
        self.input_names = tuple(nm for nm in INPUT_NAMES if nm != "depth" or use_depth)

    def _run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        torch = self._torch
        with torch.inference_mode():
            out = self.module(**{k: torch.from_numpy(v) for k, v in inputs.items()})
        if isinstance(out, Mapping):
            items = {k: out[k] for k in OUTPUT_NAMES if k in out}
        elif isinstance(out, (tuple, list)):
            if len(out) < len(OUTPUT_NAMES):
                raise BackendError(f"torch model returned {len(out)} outputs, need {len(OUTPUT_NAMES)}")
            items = dict(zip(OUTPUT_NAMES, out))
        else:
            raise BackendError(f"torch model returned {type(out).__name__}: need a dict or a tuple")
        return {k: v.detach().cpu().numpy() for k, v in items.items()}

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "path": str(self.path) if self.path else None, "threads": self.threads}


def ort_available() -> bool:
    """Whether onnxruntime imports here."""
    try:
        import onnxruntime  # noqa: F401  # deferred: the probe of the torch fallback
    except ImportError:
        return False
    return True


def load_backend(
    kind: str = "auto",
    onnx_path: str | Path | None = None,
    checkpoint: Any = None,
    threads: int = 1,
) -> Backend:
    """Build the backend a config asks for.

    Args:
        kind: ``"ort"`` (onnxruntime, needs ``onnx_path``), ``"torch"`` (needs ``checkpoint``: a path
            or a module) or ``"auto"``: onnxruntime when it imports and ``onnx_path`` is given, torch
            otherwise.
        onnx_path: the ONNX file.
        checkpoint: torch checkpoint path or ``torch.nn.Module``.
        threads: compute threads for either engine.
    """
    if kind not in ("auto", "ort", "torch"):
        raise ValueError(f"backend kind must be 'auto', 'ort' or 'torch', got {kind!r}")
    if kind == "auto":
        if onnx_path is not None and ort_available():
            kind = "ort"
        elif checkpoint is not None:
            if onnx_path is not None:
                log.warning("onnxruntime is not available: falling back to the torch backend")
            kind = "torch"
        elif onnx_path is not None:
            raise BackendError("onnxruntime is not installed and no torch checkpoint was given")
        else:
            raise BackendError("no model given: pass an ONNX file or a torch checkpoint")
    if kind == "ort":
        if onnx_path is None:
            raise BackendError("backend 'ort' needs an ONNX file")
        return OrtBackend(onnx_path, threads=threads)
    if checkpoint is None:
        raise BackendError("backend 'torch' needs a checkpoint or a module")
    return TorchBackend(checkpoint, threads=threads)


def dummy_inputs(
    n_keypoints: int, window: int, batch: int = 1, depth: bool = False, seed: int = 0
) -> dict[str, np.ndarray]:
    """Random contract-shaped inputs (tests and benchmarks)."""
    rng = np.random.default_rng(seed)
    hm = rng.uniform(0, 30, (batch, 1, window, window)).astype(np.float32)
    known = (rng.uniform(size=hm.shape) > 0.3).astype(np.float32)
    kp = np.concatenate(
        [rng.uniform(0, window, (batch, n_keypoints, 2)), rng.uniform(0, 30, (batch, n_keypoints, 1))], axis=2
    ).astype(np.float32)
    out = {
        "image": rng.uniform(0, 1, (batch, 3, IMAGE_SIZE, IMAGE_SIZE)).astype(np.float32),
        "height_map": hm * known,
        "known": known,
        "keypoints": kp,
        "kp_valid": (rng.uniform(size=(batch, n_keypoints)) > 0.2).astype(np.float32),
        "offset_in": rng.normal(0, 0.1, (batch, 3)).astype(np.float32),
    }
    if depth:
        out["depth"] = rng.uniform(1, 80, (batch, 1, IMAGE_SIZE, IMAGE_SIZE)).astype(np.float32)
    return out
