"""Command-line flags derived from a config dataclass (as transformers' ``HfArgumentParser``).

A field is declared once, with its help in ``dataclasses.field(metadata={"help": ...})``; its flag
is the field name with dashes (``batch_size`` -> ``--batch-size``), its type the annotation's, its
default the field's, and ``--help`` prints that default. Booleans get ``--x`` / ``--no-x``. Metadata
``parse`` (a function of the flag's text), ``choices``, ``flag`` (another name) and ``aliases`` (more
option strings, e.g. an old spelling) refine a field; ``repeat`` makes a tuple field a repeatable flag
(``--repair A --repair B``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import typing
from typing import Any, Iterable


def config_field(default: Any = dataclasses.MISSING, *, help: str, **metadata: Any) -> Any:
    """A dataclass field with its command-line ``help`` (and optional ``parse`` / ``choices`` /
    ``flag`` / ``aliases`` / ``format`` / ``repeat`` metadata); ``default_factory`` is passed through."""
    factory = metadata.pop("default_factory", dataclasses.MISSING)
    return dataclasses.field(default=default, default_factory=factory, metadata={"help": help, **metadata})


def parse_json_object(text: str) -> dict[str, Any]:
    """A JSON object given on the command line (an argparse ``type``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"invalid JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def parse_names(text: str) -> tuple[str, ...]:
    """A comma-separated list of names (``"fog,snow"``) as a tuple; empty items are dropped."""
    return tuple(n for n in text.split(",") if n)


def field_flag(f: dataclasses.Field) -> str:
    """The flag of a field: ``metadata["flag"]`` or ``--`` + the name with dashes."""
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _scalar_type(annotation: Any) -> Any:
    """int / float / str of ``X`` or ``X | None``; None for anything else."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    base = args[0] if len(args) == 1 else annotation
    return base if base in (int, float, str) else None


def add_config_arguments(parser: argparse.ArgumentParser, cls: type, skip: Iterable[str] = (),
                         defaults: dict[str, str] | None = None) -> None:
    """Add one flag per field of ``cls`` (except ``skip``); fields without a default are required.

    ``defaults`` replaces the printed default of a field (e.g. one computed at run time).
    """
    hints = typing.get_type_hints(cls)
    shown = defaults or {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        default = _default(f)
        text = f.metadata.get("help", "")
        kw: dict[str, Any] = {"dest": f.name, "help": text}
        if "flag" in f.metadata:
            kw["metavar"] = f.metadata["flag"].lstrip("-").replace("-", "_").upper()
        flags = (field_flag(f), *f.metadata.get("aliases", ()))
        if hints[f.name] is bool:
            parser.add_argument(*flags, action=argparse.BooleanOptionalAction, default=default,
                                help=f"{text} (default: {'on' if default else 'off'})")
            continue
        if f.metadata.get("repeat"):
            kw.update(action="append", type=str, metavar=f.name.upper())
        elif "parse" in f.metadata:
            kw["type"] = f.metadata["parse"]
        elif _scalar_type(hints[f.name]) is not None:
            kw["type"] = _scalar_type(hints[f.name])
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: no command-line type for {hints[f.name]}; give metadata 'parse'")
        if "choices" in f.metadata:
            kw["choices"] = f.metadata["choices"]
        if default is dataclasses.MISSING:
            kw["required"] = True
        else:
            kw["default"] = list(default) if f.metadata.get("repeat") else default  # append copies a list
            kw["help"] = f"{text} (default: {shown.get(f.name, _show(default))})"
        parser.add_argument(*flags, **kw)


def _show(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value) or "none"
    return "none" if value is None else str(value)


def config_from_args(cls: type, args: argparse.Namespace, **changes: Any) -> Any:
    """``cls`` built from the parsed flags of its fields, with ``changes`` applied."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**{**values, **changes})


def command_line(command: str, config: Any, always: Iterable[str] = (), skip: Iterable[str] = ()) -> str:
    """``command`` with the flags that rebuild ``config``: the fields in ``always``, then every other
    field that differs from its default (booleans and ``metadata["format"]`` fields last), except ``skip``
    (fields that are no flag)."""
    always = list(always)
    fields = {f.name: f for f in dataclasses.fields(config) if f.name not in skip}
    values, switches = [], []
    for name in always + [n for n in fields if n not in always]:
        f, value = fields[name], getattr(config, name)
        if name not in always and value == _default(f):
            continue
        if isinstance(value, bool):
            switches.append(field_flag(f) if value else "--no-" + field_flag(f)[2:])
        elif f.metadata.get("repeat"):
            values += [f"{field_flag(f)} {shlex.quote(str(v))}" for v in value]
        elif "format" in f.metadata:
            switches.append(f"{field_flag(f)} {shlex.quote(f.metadata['format'](value))}")
        else:
            values.append(f"{field_flag(f)} {shlex.quote(_show(value))}")
    return " ".join([command, *values, *switches])
