"""A stand-in VGF-Net ONNX for the integration tests: the contract's inputs and outputs, identity maths.

``height_out = height_coarse = height_map`` and ``offset_out = offset_in``, so the mapper's fused map
stays the prior wherever the prior is known. It lets the closed loop run before (and independently of)
the trained model; the tests then fly in scenes whose prior is right.
"""

from __future__ import annotations

from pathlib import Path

LOOP_MAPPER_ARGS = ("--fusion.kp-floor", "0")
"""The mapper's flags in the loop tests: the keypoint floor off, so the fused map stays exactly the prior
(an oracle the tests check). With it on, SLAM keypoints triangulated at roof edges (a T-junction
against the street behind it) raise street cells by up to ~19 m; where one lands on the goal cell the
planner plans to the nearest free cell and the drone hovers short of the goal. That is the mapper's
and SLAM's quality, measured by Table 3 and ``pipeline.live compare``, not the loop under test here;
``test_demo`` flies the fusion as shipped."""


def loop_stack_config(tmp: Path, model: Path, altitude: float):
    """The launcher config of the loop tests' stack: router + SLAM (drone d1) + mapper (``model``, the
    keypoint floor off: :data:`LOOP_MAPPER_ARGS`) + planner at ``altitude``, on a free loopback port."""
    from services.launcher import LauncherConfig  # deferred: keeps this module light for the model builders
    from tests.conftest import get_free_port  # deferred: as above

    return LauncherConfig(
        endpoint=f"tcp/127.0.0.1:{get_free_port()}",
        log_dir=str(tmp / "logs"),
        mapper=["--model", str(model), *LOOP_MAPPER_ARGS],
        planner=["--costmap.flight-altitude", f"{altitude:g}"],
        ready_timeout_s=90.0,
    )


def identity_vgf_onnx(
    path: Path, window: int = 20, n_keypoints: int = 50, depth: bool = False, raise_m: float = 0.0
) -> Path:
    """The stand-in model at ``path``; with ``raise_m`` != 0 it adds that many metres to every window it
    sees (``height_out = height_coarse = height_map + raise_m``), so a mapped cell is told from the prior."""
    import onnx
    from onnx import TensorProto, helper

    def inp(name, *shape):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["B", *shape])

    inputs = [inp("image", 3, 224, 224)]
    if depth:
        inputs.append(inp("depth", 1, 224, 224))
    inputs += [
        inp("height_map", 1, window, window),
        inp("known", 1, window, window),
        inp("keypoints", n_keypoints, 3),
        inp("kp_valid", n_keypoints),
        inp("offset_in", 3),
    ]
    outputs = [
        inp("height_out", 1, window, window),
        inp("height_coarse", 1, window, window),
        inp("offset_out", 3),
    ]
    raise_by = helper.make_tensor("raise_by", TensorProto.FLOAT, [], [float(raise_m)])
    maps = ["height_map", "raise_by"]
    nodes = [
        helper.make_node("Add", maps, ["height_out"])
        if raise_m
        else helper.make_node("Identity", ["height_map"], ["height_out"]),
        helper.make_node("Add", maps, ["height_coarse"])
        if raise_m
        else helper.make_node("Identity", ["height_map"], ["height_coarse"]),
        helper.make_node("Identity", ["offset_in"], ["offset_out"]),
    ]
    graph = helper.make_graph(
        nodes, "vgf_identity", inputs, outputs, initializer=[raise_by] if raise_m else []
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path))
    return path
