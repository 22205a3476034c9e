"""Config dataclasses are the only source of options: the CLI is generated from their fields.

A field declared with :func:`option` carries its help text and its choices
(always a module constant, never a restated list); :func:`add_options` turns
every such field of a dataclass into ``--field-name`` with the field's type,
its choices and its default shown in ``--help``. Parsed values stay ``None``
unless the user gives the flag, so :func:`explicit` knows what was set and a
preset can fill the rest (``ucap.train.planner.apply_preset``)::

    @dataclass
    class InferenceConfig:
        sampler: str = option("dpmpp_2m", "diffusion sampler", choices=SAMPLERS)

    add_options(parser, InferenceConfig)            # --sampler {heun,dpmpp_2m,euler} (default: dpmpp_2m)
    InferenceConfig(**explicit(args, InferenceConfig))
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Iterable

MISSING = dataclasses.MISSING


def option(default=MISSING, help: str = "", *, choices: Iterable | None = None, minimum: float | None = None,
           maximum: float | None = None, above: float | None = None, below: float | None = None,
           default_factory=MISSING, metavar: str | None = None, cli: bool = True):
    """A dataclass field that is also a command-line option.

    ``choices`` is the module constant of allowed values (a tuple or the keys
    of a dict); ``minimum``/``maximum`` bound numbers (inclusive),
    ``above``/``below`` exclusively (a learning rate above 0, a decay below 1);
    ``cli=False`` keeps a documented field off the command line.
    """
    metadata = {"help": help, "choices": tuple(choices) if choices is not None else None, "minimum": minimum,
                "maximum": maximum, "above": above, "below": below, "metavar": metavar, "cli": cli}
    if default_factory is not MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def field_metadata(config_class, name: str) -> dict:
    """The option metadata of field ``name``: a subclass that only changes a default inherits its help."""
    for klass in config_class.__mro__:
        f = getattr(klass, "__dataclass_fields__", {}).get(name)
        if f is not None and f.metadata:
            return f.metadata
    return {}


def _depth(config_class, name: str) -> int:
    """How far up the class hierarchy field ``name`` is documented (0: the class itself), so a
    command lists its own options before the inherited ones."""
    return next(i for i, klass in enumerate(config_class.__mro__)
                if name in vars(klass).get("__annotations__", {}) and klass.__dataclass_fields__[name].metadata)


def cli_fields(config_class) -> list[dataclasses.Field]:
    """The fields of ``config_class`` that are command-line options."""
    return [f for f in dataclasses.fields(config_class) if field_metadata(config_class, f.name).get("cli")]


def flag_name(name: str) -> str:
    return "--" + name.replace("_", "-")


def _base_type(config_class, f: dataclasses.Field):
    """The field's value type, without ``| None``."""
    hint = typing.get_type_hints(config_class)[f.name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        hint = args[0]
    return hint


def out_of_bounds(value, minimum=None, maximum=None, above=None, below=None) -> str | None:
    """The bound ``value`` breaks (``">= 0"``, ``"< 1"``...), or None when it is within them all."""
    if minimum is not None and value < minimum:
        return f">= {minimum:g}"
    if maximum is not None and value > maximum:
        return f"<= {maximum:g}"
    if above is not None and value <= above:
        return f"> {above:g}"
    if below is not None and value >= below:
        return f"< {below:g}"
    return None


def number(kind, minimum: float | None = None, maximum: float | None = None, name: str | None = None,
           above: float | None = None, below: float | None = None):
    """An argparse type: a finite ``kind`` (int or float) within the bounds (see :func:`option`)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        broken = out_of_bounds(value, minimum, maximum, above, below)
        if broken:
            raise argparse.ArgumentTypeError(f"expected a number {broken}, got {value:g}")
        return value
    parse.__name__ = name or kind.__name__
    return parse


def _number_list(name: str, kind: type, minimum):
    item = number(kind, minimum)

    def parse(text: str) -> tuple:
        try:
            return tuple(item(v) for v in text.split(","))
        except argparse.ArgumentTypeError as error:
            raise argparse.ArgumentTypeError(f"expected a comma list: {error}") from None
    parse.__name__ = name
    return parse


def _default(f: dataclasses.Field):
    return f.default_factory() if f.default_factory is not MISSING else f.default


def default_text(f: dataclasses.Field) -> str:
    value = _default(f)
    if value is MISSING:
        return "required"
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in value) or "none"
    return f"{value:g}" if isinstance(value, float) else str(value)


def add_options(parser: argparse.ArgumentParser, config_class, *, exclude: Iterable[str] = (),
                required: Iterable[str] = (), defaults: dict | None = None) -> list[str]:
    """Add ``--field-name`` for every option field of ``config_class``; returns the field names added.

    ``required`` fields must be given; ``defaults`` overrides the default shown
    in ``--help`` (a preset's value, say) without changing what is parsed.
    """
    exclude, required, defaults = set(exclude), set(required), defaults or {}
    added = []
    for f in sorted(cli_fields(config_class), key=lambda f: (f.name not in required, _depth(config_class, f.name))):
        if f.name in exclude:
            continue
        meta, kind = field_metadata(config_class, f.name), _base_type(config_class, f)
        kwargs = {"dest": f.name, "default": None}
        help_text = meta["help"]
        shown = defaults.get(f.name, None if f.name in required else default_text(f))
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif kind in (int, float):
            kwargs["type"] = number(kind, meta["minimum"], meta["maximum"], above=meta["above"],
                                    below=meta["below"])
        elif typing.get_origin(kind) is tuple:
            kwargs["type"] = _number_list("list", typing.get_args(kind)[0], meta["minimum"])
        if meta["choices"] is not None:
            kwargs["choices"] = meta["choices"]
        if meta["metavar"]:
            kwargs["metavar"] = meta["metavar"]
        if f.name in required:
            kwargs["required"] = True
        if shown is not None:
            help_text = f"{help_text} (default: {shown})" if help_text else f"default: {shown}"
        parser.add_argument(flag_name(f.name), help=help_text.replace("%", "%%"), **kwargs)  # argparse formats help
        added.append(f.name)
    return added


def explicit(args: argparse.Namespace, config_class, exclude: Iterable[str] = ()) -> dict:
    """The option fields of ``config_class`` the user set on the command line."""
    exclude = set(exclude)
    return {f.name: getattr(args, f.name) for f in cli_fields(config_class)
            if f.name not in exclude and getattr(args, f.name, None) is not None}


def default_of(config_class, name: str):
    """The default of field ``name`` of ``config_class`` (so callers never restate it)."""
    return _default(config_class.__dataclass_fields__[name])


def validate(config) -> None:
    """Check every option field of a config instance against its choices and bounds (what the CLI
    checks when parsing), so a config built in Python or by a preset fails the same way."""
    from ucap.core.errors import UcapError

    for f in cli_fields(type(config)):
        meta, value = field_metadata(type(config), f.name), getattr(config, f.name)
        if value is None:
            continue
        if meta["choices"] is not None and value not in meta["choices"]:
            raise UcapError(f"unknown {f.name} {value!r}; choose from {', '.join(map(str, meta['choices']))}")
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                continue
            if not math.isfinite(v):
                raise UcapError(f"{f.name} must be a finite number, got {v!r}")
            broken = out_of_bounds(v, meta["minimum"], meta["maximum"], meta["above"], meta["below"])
            if broken:
                raise UcapError(f"{f.name} must be {broken}, got {v!r}")
