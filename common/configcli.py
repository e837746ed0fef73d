"""Typed configs on the command line: a dataclass becomes an argparse CLI, loadable from a file.

Every service declares one config dataclass with a docstring under each field (or
``field(metadata={"help": ...})``); ``parse_config`` turns it into ``--help`` text and options, and
reads ``--config FILE`` (``.json`` or ``.toml``) with the same field names. Precedence: defaults <
config file < command line. Nested dataclass fields become dotted options (``--runtime.drone-id``) and
nested tables in the file; a ``dict`` field is a table of config files only. A field with
``metadata={"cli": False}`` is not an option (config files only). A top-level field with
``field(metadata={"positional": True})`` is a positional argument (``vgf-annotate DATASET``), also
settable from the file.
``--print-config`` prints the resolved config as JSON and exits.

::

    @dataclass
    class MapperConfig:
        runtime: RuntimeConfig = field(default_factory=lambda: RuntimeConfig(service="mapper"))
        window: int = 20
        \"\"\"Window size, cells.\"\"\"

    cfg = parse_config(MapperConfig, argv, prog="vgf-mapper", description="VGF-Net height mapper")
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import sys
import tomllib
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from proto.schema import field_docs

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file or option names an unknown field or holds a value of the wrong type."""


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _default_of(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _convert(tp: Any, value: Any, where: str, base: Any = None) -> Any:
    """Convert a file / CLI value to the annotated type (strict: no silent type changes)."""
    inner, optional = _unwrap_optional(tp)
    if value is None:
        if optional:
            return None
        raise ConfigError(f"{where}: null is not allowed")
    if dataclasses.is_dataclass(inner) and isinstance(inner, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table / object, got {type(value).__name__}")
        return _build(inner, value, where, base)
    origin = typing.get_origin(inner)
    if origin is typing.Literal:
        choices = typing.get_args(inner)
        if value not in choices:
            raise ConfigError(f"{where}: {value!r} is not one of {list(choices)}")
        return value
    if origin in (list, tuple):
        args = typing.get_args(inner)
        item = args[0] if args else str
        if isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        items = [_convert(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if origin is list else tuple(items)
    if inner is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("1", "true", "yes", "on", "0", "false", "no", "off"):
            return value.lower() in ("1", "true", "yes", "on")
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if inner is float:
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if inner is int:
        if isinstance(value, bool) or isinstance(value, float):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if inner is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if inner is Path:
        return Path(value)
    return value


def _build(cls: type[T], data: dict[str, Any], where: str = "", base: Any = None) -> T:
    """Build ``cls`` from ``data``; fields absent from ``data`` come from ``base`` (an instance) if given."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown option(s) {unknown}; known: {sorted(fields)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = f"{where}.{name}" if where else name
        tp = hints[name]
        fallback = getattr(base, name) if base is not None else _default_of(f)
        if name in data:
            nested_base = fallback if dataclasses.is_dataclass(fallback) else None
            kwargs[name] = _convert(tp, data[name], sub, nested_base)
        elif base is not None:
            kwargs[name] = fallback
        elif dataclasses.is_dataclass(_unwrap_optional(tp)[0]) and fallback is not dataclasses.MISSING:
            kwargs[name] = fallback
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise ConfigError(f"{where or cls.__name__}: {e}") from None


def config_from_dict(cls: type[T], data: dict[str, Any]) -> T:
    """Build a config dataclass from a (possibly nested) dict; unknown keys are an error."""
    return _build(cls, dict(data))


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a ``.json`` or ``.toml`` config file into a dict."""
    p = Path(path)
    text = p.read_text()
    if p.suffix.lower() == ".toml":
        return tomllib.loads(text)
    data = json.loads(text)
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be an object")
    return data


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config as plain data (for ``--print-config`` and files)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def help_escape(text: str) -> str:
    """``text`` as an argparse help string: argparse %-formats help (``%(default)s``), so ``%`` -> ``%%``."""
    return text.replace("%", "%%")


def _add_options(parser: argparse.ArgumentParser, cls: type, prefix: str, defaults: Any) -> None:
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    group = parser.add_argument_group(prefix.rstrip(".") or None) if prefix else parser
    for f in dataclasses.fields(cls):
        if not f.init or f.metadata.get("cli") is False:  # cli=False: config files only
            continue
        tp = hints[f.name]
        inner, optional = _unwrap_optional(tp)
        default = getattr(defaults, f.name) if defaults is not None else _default_of(f)
        dest = prefix + f.name
        if isinstance(inner, type) and dataclasses.is_dataclass(inner):
            _add_options(parser, inner, dest + ".", default if default is not dataclasses.MISSING else None)
            continue
        if inner is dict or typing.get_origin(inner) is dict:
            continue  # a table: config files only
        flag = "--" + dest.replace("_", "-")
        shown = "required" if default is dataclasses.MISSING else f"default: {default!r}"
        # argparse %-formats help texts: a literal % (a "95%" in a docstring, a default of "50%") is doubled
        help_text = help_escape(f"{docs.get(f.name, '')} ({shown})".strip())
        origin = typing.get_origin(inner)
        if f.metadata.get("positional") and not prefix:
            many = origin in (list, tuple)
            group.add_argument(
                dest,
                metavar=f.name.upper(),
                nargs="*" if many else "?",
                default=argparse.SUPPRESS,
                help=help_text,
            )
            continue
        kwargs: dict[str, Any] = {"dest": dest, "help": help_text, "default": argparse.SUPPRESS}
        if inner is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif origin in (list, tuple):  # --tags a b, or repeated: --tags a --tags b (the CLI's list wins)
            kwargs["nargs"] = "*"
            kwargs["action"] = "extend"
            kwargs["metavar"] = "VALUE"
        elif origin is typing.Literal:
            kwargs["choices"] = list(typing.get_args(inner))
        else:
            kwargs["metavar"] = getattr(inner, "__name__", "VALUE").upper()
        group.add_argument(flag, **kwargs)


def build_parser(
    cls: type, prog: str | None = None, description: str | None = None
) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` with one option per field of ``cls`` plus ``--config`` and ``--print-config``."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description=description or (inspect.getdoc(cls) or "").split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--config", metavar="FILE", default=argparse.SUPPRESS, help="JSON or TOML file of options"
    )
    parser.add_argument(
        "--print-config",
        action="store_true",
        default=False,
        help="print the resolved config as JSON and exit",
    )
    _add_options(parser, cls, "", None)
    return parser


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def parse_config(
    cls: type[T],
    argv: list[str] | None = None,
    prog: str | None = None,
    description: str | None = None,
) -> T:
    """Parse ``argv`` (default ``sys.argv[1:]``) into a ``cls`` instance. Exits with status 2 on bad input."""
    parser = build_parser(cls, prog, description)
    ns = vars(parser.parse_args(argv))
    print_config = ns.pop("print_config", False)
    file_data: dict[str, Any] = {}
    path = ns.pop("config", None)
    try:
        if path is not None:
            file_data = load_config_file(path)
        cfg = config_from_dict(cls, _merge(file_data, _nest(ns)))
    except (ConfigError, ValueError, OSError) as e:
        parser.error(str(e))
    if print_config:
        json.dump(to_dict(cfg), sys.stdout, indent=2)
        sys.stdout.write("\n")
        raise SystemExit(0)
    return cfg


def run_command(
    commands: dict[str, tuple[type, Callable[[Any], int | None]]],
    argv: list[str] | None,
    prog: str,
    doc: str,
) -> int:
    """A command of sub-commands, each one typed config: ``argv[0]`` names the sub-command, the rest is
    parsed into its config class with :func:`parse_config` and handed to its function, whose status is
    returned. No or an unknown sub-command prints the usage and ``doc`` (status 2; ``--help``: 0)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in commands:
        asked = bool(argv) and argv[0] in ("-h", "--help")
        print(f"usage: {prog} {{{','.join(commands)}}} [--help] [OPTIONS]\n\n{doc.strip()}")
        if argv and not asked:
            print(f"{prog}: unknown command {argv[0]!r}", file=sys.stderr)
        return 0 if asked else 2
    cls, run = commands[argv[0]]
    summary = (inspect.getdoc(cls) or "").split("\n")[0]
    return int(run(parse_config(cls, argv[1:], prog=f"{prog} {argv[0]}", description=summary)) or 0)
