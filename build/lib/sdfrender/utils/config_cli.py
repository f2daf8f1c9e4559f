"""Command-line options generated from config dataclasses.

A config field made with :func:`option` carries its help text; nested config
dataclasses contribute their own fields. The CLI is built from the configs,
so the help text and the defaults live in one place.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing


def option(default=dataclasses.MISSING, help: str = "", **argparse_kwargs):
    """A dataclass field with CLI help (``positional=True`` for a positional argument)."""
    metadata = {"help": help, **argparse_kwargs}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def add_arguments(parser: argparse.ArgumentParser, config_type: type) -> None:
    hints = typing.get_type_hints(config_type)
    for field in dataclasses.fields(config_type):
        kind = hints[field.name]
        if dataclasses.is_dataclass(kind):
            add_arguments(parser, kind)
            continue
        metadata = dict(field.metadata)
        help_text = metadata.pop("help", "")
        positional = metadata.pop("positional", False)
        kwargs = _argparse_kind(kind, field)
        kwargs.update(metadata)
        if field.default not in (dataclasses.MISSING, "", None, False) and not positional:
            help_text += f" (default: {_show(field.default)})"
        name = field.name if positional else "--" + field.name.replace("_", "-")
        if not positional and field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            kwargs["required"] = True
        parser.add_argument(name, help=help_text, **kwargs)


def from_arguments(config_type: type, namespace: argparse.Namespace):
    hints = typing.get_type_hints(config_type)
    values = {}
    for field in dataclasses.fields(config_type):
        kind = hints[field.name]
        value = from_arguments(kind, namespace) if dataclasses.is_dataclass(kind) else getattr(namespace, field.name)
        values[field.name] = tuple(value) if isinstance(field.default, tuple) else value
    return config_type(**values)


def _argparse_kind(kind, field) -> dict:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if kind is bool:
        return {"action": "store_true" if field.default is False else argparse.BooleanOptionalAction, "default": field.default}
    if origin is list:
        return {"type": args[0], "nargs": "+" if field.metadata.get("positional") else "*", "default": _default(field)}
    if origin is tuple:
        return {"type": args[0], "nargs": len(args), "default": field.default, "metavar": tuple(a.__name__.upper() for a in args)}
    return {"type": kind, "default": _default(field)}


def _default(field):
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None if field.default is dataclasses.MISSING else field.default


def _show(value) -> str:
    if isinstance(value, tuple):
        return " ".join(map(str, value))
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)
