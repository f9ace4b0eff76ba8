"""What every driver provides: a streaming decoder from raw chunks to typed items.

A driver turns the raw bytes of one port into decoded items (frames or messages) and those into
measurement records (:mod:`drivers.records`). Ports, recordings, replays and ``relpose
decode`` all go through this one interface, so a replay pushes the recorded bytes through the
same code as a live run.
"""

from __future__ import annotations

import collections.abc
import importlib
import inspect
import math
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from drivers.records import OdometrySample, RangeSample

Measurement = RangeSample | OdometrySample


class StreamDecoder(Protocol):
    """Incremental decoder for one port. Never raises on any byte sequence."""

    driver: str

    def feed(self, chunk: bytes, host_time_ns: int) -> list[Any]:
        """Consume a chunk of any size; return the items completed by it, in stream order."""
        ...

    def measurements(self, item: Any, host_time_ns: int) -> list[Measurement]:
        """The measurement records carried by one decoded item (may be empty)."""
        ...

    def to_json(self, item: Any) -> dict[str, Any]:
        """A JSON-ready dict of one decoded item (the ``relpose decode --jsonl`` line)."""
        ...

    def counters(self) -> dict[str, int]:
        """Diagnostics: items by kind, checksum failures, bytes discarded, ..."""
        ...


# driver name -> "module:factory"; the factory takes the driver options from the config.
DRIVERS: dict[str, str] = {
    "linktrack": "drivers.linktrack:NLinkReader",
    "mavlink": "drivers.mavlink_odometry:MavlinkOdometryDecoder",
    "serial-odometry": "drivers.serial_odometry:SerialOdometryDecoder",
}


class OptionError(ValueError):
    """A bad decoder option: ``option`` names it (``None`` when no single option is at fault)."""

    def __init__(self, option: str | None, message: str) -> None:
        self.option = option
        self.message = message
        super().__init__(f"{option}: {message}" if option else message)

    def __reduce__(self) -> tuple[Any, ...]:
        return (OptionError, (self.option, self.message))


def _describe(annotation: Any) -> str:
    """Readable name of a type annotation for error messages."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation is type(None):
        return "null"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(a) for a in args)
    if origin is tuple and args and args[-1] is not Ellipsis:
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    if origin in (tuple, list, collections.abc.Sequence, collections.abc.Iterable):
        if not args:
            return "a list"
        plural = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}
        return f"a list of {plural.get(args[0], _describe(args[0]))}"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        annotation, getattr(annotation, "__name__", str(annotation))
    )


def type_error(value: Any, annotation: Any) -> str | None:
    """Why a plain config value (YAML scalars, lists, mappings) does not fit ``annotation``.

    ``None`` when it fits. Booleans are not numbers, integers are numbers, numbers must be
    finite, a string is not a list; annotations this does not know are accepted.
    """
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if annotation is Any:
        return None
    if origin in (types.UnionType, typing.Union):
        if any(type_error(value, arm) is None for arm in args):
            return None
    elif origin is typing.Literal:
        if value in args and not isinstance(value, bool):
            return None
    elif origin in (tuple, list, collections.abc.Sequence, collections.abc.Iterable):
        if not isinstance(value, list | tuple):
            return f"expected {_describe(annotation)}, got {value!r}"
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                return f"expected {_describe(annotation)}, got {len(value)} items"
            pairs = list(zip(value, args, strict=True))
        else:
            pairs = [(v, args[0]) for v in value] if args else []
        for i, (item, arm) in enumerate(pairs):
            problem = type_error(item, arm)
            if problem is not None:
                return f"item {i}: {problem}"
        return None
    elif annotation is type(None):
        if value is None:
            return None
    elif annotation is bool:
        if isinstance(value, bool):
            return None
    elif annotation is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return None
    elif annotation is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            if math.isfinite(value):
                return None
            return f"must be finite, got {value!r}"
    elif annotation is str:
        if isinstance(value, str):
            return None
    else:
        return None
    return f"expected {_describe(annotation)}, got {value!r}"


def check_options(factory: Callable[..., Any], options: Mapping[str, Any]) -> None:
    """Option names and types against the factory's signature (:class:`OptionError`)."""
    params = {
        name: p
        for name, p in inspect.signature(factory).parameters.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    hints = typing.get_type_hints(factory.__init__ if inspect.isclass(factory) else factory)
    for name, value in options.items():
        if name not in params:
            known = ", ".join(params) or "none"
            raise OptionError(name, f"unknown option (known: {known})")
        problem = type_error(value, hints.get(name, Any))
        if problem is not None:
            raise OptionError(name, problem)


def _construct(factory: Callable[..., Any], options: Mapping[str, Any]) -> Any:
    """The factory's result; its own ValueError attributed to one option where possible.

    A message starting ``"name: "`` names its option. Otherwise the option that fails when
    given alone is the culprit (the defaults of the others being valid).
    """
    try:
        return factory(**options)
    except (TypeError, ValueError) as exc:
        message = str(exc)
        head, sep, rest = message.partition(": ")
        if sep and head in options:
            raise OptionError(head, rest) from None
        alone = []
        for name in options:
            try:
                factory(**{name: options[name]})
            except (TypeError, ValueError):
                alone.append(name)
        raise OptionError(alone[0] if len(alone) == 1 else None, message) from None


def decoder_factory(driver: str) -> Callable[..., StreamDecoder]:
    """The decoder factory of a driver by its configured name (ValueError if unknown)."""
    try:
        target = DRIVERS[driver]
    except KeyError:
        known = ", ".join(sorted(DRIVERS)) or "none"
        raise ValueError(f"unknown driver {driver!r} (known: {known})") from None
    module_name, factory = target.split(":")
    return getattr(importlib.import_module(module_name), factory)


def make_decoder(driver: str, options: Mapping[str, Any] | None = None) -> StreamDecoder:
    """Create the streaming decoder of a driver by its configured name.

    Options are checked against the factory's signature first (unknown names, types); a bad
    option raises :class:`OptionError` naming it, never a ``TypeError``.
    """
    factory = decoder_factory(driver)
    opts = dict(options or {})
    check_options(factory, opts)
    return _construct(factory, opts)
