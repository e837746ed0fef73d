"""The typed-config CLI (``common.configcli``): field docs become ``--help``, files and options."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest

from common.configcli import ConfigError, build_parser, config_from_dict, field_docs, parse_config
from services.runtime.config import RuntimeConfig


@dataclass
class DemoConfig:
    """Demo service."""

    runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="demo", instance="x"))
    """How to join Zenoh."""
    window: int = 20
    """Window size, cells."""
    cell: float = 2.0
    """Cell size, metres."""
    fast: bool = False
    """Use the fast path."""
    tags: list[str] = field(default_factory=list)
    """Free tags."""
    model: str | None = None
    """ONNX model path."""


def test_field_docstrings_become_help():
    docs = field_docs(DemoConfig)
    assert docs["window"] == "Window size, cells."
    text = build_parser(DemoConfig, prog="demo").format_help()
    for needle in (
        "--window",
        "Window size, cells.",
        "--runtime.drone-id",
        "--config",
        "--no-fast",
        "default: 20",
    ):
        assert needle in text


def test_defaults_file_and_cli_precedence(tmp_path):
    jf = tmp_path / "c.json"
    jf.write_text(json.dumps({"window": 30, "cell": 1, "runtime": {"drone_id": "d9"}}))
    cfg = parse_config(DemoConfig, ["--config", str(jf), "--cell", "0.5", "--fast", "--tags", "a", "b"])
    assert (cfg.window, cfg.cell, cfg.fast, cfg.tags) == (30, 0.5, True, ["a", "b"])
    assert cfg.runtime.drone_id == "d9"
    assert cfg.runtime.service == "demo" and cfg.runtime.instance == "x"  # nested defaults survive
    tf = tmp_path / "c.toml"
    tf.write_text('window = 12\nmodel = "m.onnx"\n[runtime]\nconnect = ["tcp/127.0.0.1:7001"]\n')
    cfg = parse_config(DemoConfig, ["--config", str(tf), "--runtime.drone-id", "d2"])
    assert (cfg.window, cfg.model, cfg.runtime.connect, cfg.runtime.drone_id) == (
        12,
        "m.onnx",
        ["tcp/127.0.0.1:7001"],
        "d2",
    )
    assert parse_config(DemoConfig, []).window == 20


def test_bad_options_exit_with_a_message(tmp_path, capsys):
    jf = tmp_path / "c.json"
    jf.write_text(json.dumps({"windw": 3}))
    with pytest.raises(SystemExit) as info:
        parse_config(DemoConfig, ["--config", str(jf)])
    assert info.value.code == 2 and "windw" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_config(DemoConfig, ["--window", "3.5"])
    with pytest.raises(SystemExit):
        parse_config(DemoConfig, ["--runtime.drone-id", "a/b"])
    with pytest.raises(ConfigError, match="integer"):
        config_from_dict(DemoConfig, {"window": 2.5})


def test_print_config(capsys):
    with pytest.raises(SystemExit) as info:
        parse_config(DemoConfig, ["--window", "7", "--print-config"])
    assert info.value.code == 0
    assert json.loads(capsys.readouterr().out)["window"] == 7


def test_a_list_option_takes_values_after_one_flag_or_repeated_flags(tmp_path):
    jf = tmp_path / "c.json"
    jf.write_text(json.dumps({"tags": ["from-file"]}))
    assert parse_config(DemoConfig, ["--tags", "a", "b"]).tags == ["a", "b"]
    assert parse_config(DemoConfig, ["--tags", "a", "--tags", "b", "c"]).tags == ["a", "b", "c"]
    assert parse_config(DemoConfig, ["--config", str(jf)]).tags == ["from-file"]
    assert parse_config(DemoConfig, ["--config", str(jf), "--tags", "x"]).tags == ["x"]  # replaced, not added


@dataclass
class WithPositional:
    dataset: str = field(metadata={"positional": True})
    """The dataset folder."""
    inputs: list[str] = field(default_factory=list, metadata={"positional": True})
    workers: int = 1


def test_a_positional_field_is_an_argument_or_comes_from_the_file(tmp_path, capsys):
    cfg = parse_config(WithPositional, ["data/ds", "a", "b", "--workers", "2"])
    assert (cfg.dataset, cfg.inputs, cfg.workers) == ("data/ds", ["a", "b"], 2)
    jf = tmp_path / "c.json"
    jf.write_text(json.dumps({"dataset": "from-file"}))
    assert parse_config(WithPositional, ["--config", str(jf)]).dataset == "from-file"
    assert "DATASET" in build_parser(WithPositional, prog="x").format_help()
    with pytest.raises(SystemExit):
        parse_config(WithPositional, [])  # required, given nowhere


@dataclass
class Inner:
    size: int = 20


@dataclass
class WithHidden:
    window: Inner = field(default_factory=Inner, metadata={"cli": False})
    """Set from files only."""
    cell: float = 2.0


def test_a_field_marked_cli_false_is_no_option_but_a_file_may_set_it(tmp_path):
    assert "--window" not in build_parser(WithHidden, prog="x").format_help()
    with pytest.raises(SystemExit):
        parse_config(WithHidden, ["--window.size", "30"])
    jf = tmp_path / "c.json"
    jf.write_text(json.dumps({"window": {"size": 30}}))
    assert parse_config(WithHidden, ["--config", str(jf)]).window.size == 30
