"""Turn plain YAML data into frozen, validated dataclasses, with errors that name the field path.

A config class is a frozen dataclass whose fields carry their type and, optionally, a range and a
one-line doc in ``field(metadata=...)`` (built with :func:`spec`). :func:`parse` walks the data,
rejects unknown keys, checks types and ranges, and raises :class:`~flightlab.errors.ConfigError`
whose ``path`` is the dotted path of the offending value (``agents[1].start``). Cross-field checks
live in each class's ``__post_init__`` and raise ``ConfigError`` with a path relative to that
class; :func:`parse` prefixes it. Field types: ``bool``, ``int``, ``float``, ``str``, ``Literal``,
tuples, config classes, ``X | None``, ``dict[str, X]`` (a mapping of names, each checked at
``path.name``) and ``Any`` (plain data that a later step validates, such as a sweep's overrides of
mission fields).

The data may come from a hostile file, so every check is bounded: a string or a list longer than
:data:`MAX_CHARS` or :data:`MAX_ITEMS` is rejected before it is walked, one longer than its
field's ``max_len`` once converted, and a message quotes a value only as a short prefix
(:func:`short_repr`), never whole.

Example::

    @dataclass(frozen=True)
    class Gains:
        k_v: float = spec(1.0, lo=0.0, doc="speed gain, 1/s")

    parse(Gains, {"k_v": 2.0}, "policy")   # Gains(k_v=2.0)
    parse(Gains, {"k_w": 2.0}, "policy")   # ConfigError: policy.k_w: unknown key ...
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
import types
import typing
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

from flightlab.errors import ConfigError

T = TypeVar("T")
_MISSING = dataclasses.MISSING

#: The longest string any field takes (a field's ``max_len`` may lower it), characters.
MAX_CHARS = 4096
#: The longest list any field takes (a field's ``max_len`` may lower it), items.
MAX_ITEMS = 10_000
#: The longest quotation of a value in an error message, characters.
QUOTE_CHARS = 60

_repr = reprlib.Repr()
_repr.maxlevel, _repr.maxtuple, _repr.maxlist, _repr.maxdict, _repr.maxset = 2, 4, 4, 4, 4
_repr.maxstring = _repr.maxlong = _repr.maxother = QUOTE_CHARS


def short_repr(value: Any, limit: int = QUOTE_CHARS) -> str:
    """``repr(value)`` cut to at most ``limit`` characters, without building the whole repr.

    A value of a hostile file can be a tree of aliases whose full repr is gigabytes, or a string
    of a megabyte: an error message quotes only this prefix.
    """
    text = _repr.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def spec(
    default: Any = _MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    max_len: int | None = None,
    doc: str = "",
) -> Any:
    """A dataclass field with an optional range ``[lo, hi]`` (``lo_open``: ``lo`` excluded).

    ``max_len``: the most characters of a string field or items of a list field (at most
    :data:`MAX_CHARS` or :data:`MAX_ITEMS`, which apply to every field).
    """
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "max_len": max_len, "doc": doc}
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed in frozen configs")
    return dataclasses.field(default=default, metadata=meta)


def join(path: str, key: str | int) -> str:
    """Extend a dotted field path by a key or a list index."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def short_text(text: str, limit: int = QUOTE_CHARS) -> str:
    """``text`` on one line, cut to at most ``limit`` characters (for messages)."""
    text = " ".join(text[: 4 * limit].split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def key_text(key: Any) -> str:
    """A mapping key as it may appear in a field path: itself if short and printable."""
    if isinstance(key, str) and key.isprintable() and len(key) <= 40:
        return key
    return short_repr(key, 40)


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " or ".join(repr(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_type_name(args[0])}"
        return f"a list of {len(args)} numbers" if all(a is float for a in args) else "a list"
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp) or origin is dict:
        return "a mapping"
    if tp is Any:
        return "a value"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, str(tp)
    )


def _check_len(value: Any, path: str, max_len: int | None = None) -> None:
    """Reject a string or list longer than ``max_len`` (at most the global caps)."""
    if isinstance(value, str):
        limit, unit = min(max_len or MAX_CHARS, MAX_CHARS), "characters"
    elif isinstance(value, (list, tuple)):
        limit, unit = min(max_len or MAX_ITEMS, MAX_ITEMS), "items"
    else:
        return
    if len(value) > limit:
        raise ConfigError(
            path,
            f"is {len(value)} {unit} long, above the limit of {limit}; shorten it "
            f"(starts {short_repr(value, 40)})",
        )


def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, path)
        raise TypeError(f"unsupported union {tp}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(path, f"must be {_type_name(tp)}, got {short_repr(value)}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(path, f"must be {_type_name(tp)}, got {short_repr(value)}")
        _check_len(value, path)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, join(path, i)) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(path, f"must be {_type_name(tp)}, got {len(value)} values")
        return tuple(_convert(a, v, join(path, i)) for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        return parse(tp, value, path)
    if origin is dict:
        return _convert_mapping(get_args(tp)[1], value, path)
    if tp is Any:
        # Plain data passed on as it is, for a later validation that knows its type (a sweep's
        # overrides of mission fields); only its size is bounded here.
        _check_len(value, path)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"must be true or false, got {short_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"must be an integer, got {short_repr(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, f"must be a number, got {short_repr(value)}")
        if not math.isfinite(value):
            raise ConfigError(path, f"must be a finite number, got {short_repr(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str) or not value:
            raise ConfigError(path, f"must be a non-empty string, got {short_repr(value)}")
        _check_len(value, path)
        return value
    raise TypeError(f"unsupported config type {tp} at {path}")


def _convert_mapping(value_tp: Any, value: Any, path: str) -> dict[str, Any]:
    """A ``dict[str, T]`` field: a mapping of non-empty string keys (field names, dotted paths)
    to values of type ``T``, each checked at ``path.key``."""
    if not isinstance(value, dict):
        raise ConfigError(path, f"must be a mapping of names to values, got {short_repr(value)}")
    _check_len(list(value), path)
    out = {}
    for key, item in value.items():
        kpath = join(path, key_text(key))
        if not isinstance(key, str) or not key:
            raise ConfigError(kpath, "keys here must be non-empty strings")
        _check_len(key, kpath)
        out[key] = _convert(value_tp, item, kpath)
    return out


def _check_range(meta: typing.Mapping[str, Any], value: Any, path: str) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, (int, float)) or v is None:
            continue
        if lo is not None and (v <= lo if meta.get("lo_open") else v < lo):
            op = ">" if meta.get("lo_open") else ">="
            raise ConfigError(path, f"must be {op} {lo}, got {short_repr(v)}")
        if hi is not None and v > hi:
            raise ConfigError(path, f"must be <= {hi}, got {short_repr(v)}")


def parse(cls: type[T], data: Any, path: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data`` (a mapping), validating every field."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path, f"must be a mapping of keys to values, got {type(data).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(join(path, key_text(key)), f"unknown key; known keys here: {known}")
    kwargs: dict[str, Any] = {}
    for name, fld in fields.items():
        fpath = join(path, name)
        if name in data:
            value = _convert(hints[name], data[name], fpath)
            _check_len(value, fpath, fld.metadata.get("max_len"))
            _check_range(fld.metadata, value, fpath)
            kwargs[name] = value
        elif fld.default is _MISSING and fld.default_factory is _MISSING:
            raise ConfigError(fpath, f"is required ({_type_name(hints[name])})")
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise ConfigError(join(path, err.path) if err.path else path, err.problem) from None


def to_data(obj: Any) -> Any:
    """The plain (YAML/JSON-ready) form of a config object: the fully resolved configuration."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_data(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, tuple):
        return [to_data(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_data(v) for k, v in obj.items()}
    return obj
