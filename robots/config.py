"""Typed configuration: dataclasses filled from TOML tables, validated with errors that name
the file, the key and the reason.

Every config dataclass field may carry ``metadata={"min": x, "max": y, "choices": (...),
"gt": x, "lt": y}`` bounds (`field`); `from_dict` enforces them and refuses unknown keys, and
`check_fields` checks them (and the field types) on a config built in code or from JSON.
"""

from __future__ import annotations

import dataclasses
import numbers
import types
import typing
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        super().__init__(f"{source}: {key}: {reason}")


def check_bounds(source: str, key: str, value: Any, meta: typing.Mapping[str, Any]) -> None:
    """Enforce a field's bounds (`field`'s min, max, gt, lt, choices, length) on `value`.

    Raises:
        ConfigError: Naming `source`, `key` and the bound broken.
    """
    if "choices" in meta and value is not None and value not in meta["choices"]:
        raise ConfigError(
            source, key, f"must be one of {', '.join(map(repr, meta['choices']))}, got {value!r}"
        )
    values = value if isinstance(value, list | tuple) else [value]
    for v in values:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        if "min" in meta and v < meta["min"]:
            raise ConfigError(source, key, f"must be >= {meta['min']}, got {v!r}")
        if "gt" in meta and v <= meta["gt"]:
            raise ConfigError(source, key, f"must be > {meta['gt']}, got {v!r}")
        if "max" in meta and v > meta["max"]:
            raise ConfigError(source, key, f"must be <= {meta['max']}, got {v!r}")
        if "lt" in meta and v >= meta["lt"]:
            raise ConfigError(source, key, f"must be < {meta['lt']}, got {v!r}")
    if "length" in meta and isinstance(value, list | tuple) and len(value) != meta["length"]:
        raise ConfigError(source, key, f"must have {meta['length']} values, got {len(value)}")


def _convert(source: str, key: str, tp: Any, value: Any) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(source, key, a, value)
            except ConfigError as e:
                errors.append(e.reason)
        raise ConfigError(source, key, "; ".join(errors))
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):  # built already (and checked by its own __post_init__)
            return value
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"must be a table, got {type(value).__name__}")
        return from_dict(tp, value, source, prefix=key)
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(source, key, f"must be a list, got {type(value).__name__}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(source, key, f"must have {len(args)} values, got {len(value)}")
            return tuple(
                _convert(source, f"{key}.{i}", a, v)
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            )
        inner = args[0] if args else Any
        items = [_convert(source, f"{key}.{i}", inner, v) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"must be a table, got {type(value).__name__}")
        return dict(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(source, key, f"must be a number, got {value!r}")
        f = float(value)
        if f != f or f in (float("inf"), float("-inf")):
            raise ConfigError(source, key, f"must be finite, got {value!r}")
        return f
    if tp is int:  # numbers.Integral: numpy's integers too (configs built in code)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ConfigError(source, key, f"must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, key, f"must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(source, key, f"must be a string, got {value!r}")
        return value
    return value


def from_dict(cls: type[T], data: dict[str, Any], source: str = "<config>", prefix: str = "") -> T:
    """Build dataclass `cls` from a TOML table, refusing unknown keys and bad values.

    Args:
        cls: The dataclass type.
        data: The table (missing keys take the dataclass defaults).
        source: File name for error messages.
        prefix: Dotted key of this table, for error messages.
    """
    assert dataclasses.is_dataclass(cls)
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in data:
        if k not in fields:
            raise ConfigError(
                source,
                f"{prefix}.{k}" if prefix else k,
                f"unknown key (known: {', '.join(sorted(fields))})",
            )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            continue
        key = f"{prefix}.{name}" if prefix else name
        value = _convert(source, key, hints[name], data[name])
        check_bounds(source, key, value, f.metadata)
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:  # checks in __post_init__ or missing required keys
        raise ConfigError(source, prefix or cls.__name__, str(e)) from None
    for name, f in fields.items():  # defaults are checked too: they must obey the same bounds
        if name not in data:
            key = f"{prefix}.{name}" if prefix else name
            check_bounds(source, key, getattr(obj, name), f.metadata)
    post = getattr(obj, "validate", None)
    if callable(post):
        try:
            post()
        except ConfigError:
            raise
        except ValueError as e:
            raise ConfigError(source, prefix or cls.__name__, str(e)) from None
    return obj


def check_fields(obj: Any, prefix: str = "") -> None:
    """Check every field of config dataclass instance `obj` against its type and its `field`
    bounds, as `from_dict` checks a TOML table: for configs built in code or read from JSON
    (call it from ``__post_init__``).

    Args:
        obj: The dataclass instance.
        prefix: Dotted name of the table `obj` is (e.g. "lstm"), put before the field's name.

    Raises:
        ValueError: ``"<prefix>.<field>: <reason>"`` for the first field that breaks its type
            or bounds.
    """
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        try:
            _convert("", key, hints[f.name], value)
            check_bounds("", key, value, f.metadata)
        except ConfigError as e:
            raise ValueError(f"{e.key}: {e.reason}") from None


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """`get_type_hints` of `cls`, resolved once (configs are built in loops)."""
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = get_type_hints(cls)
    return hints


def to_dict(obj: Any) -> Any:
    """Plain TOML-able dict of a config dataclass (tuples become lists, None dropped)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: to_dict(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if getattr(obj, f.name) is not None
        }
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def field(
    default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING, **bounds: Any
) -> Any:
    """A dataclass field with validation bounds (min, max, gt, lt, choices, length); other
    keys (``help``, ``flag``, ``metavar``) describe it to a command line (`estimator.cli.
    add_options`) and are not checked."""
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=bounds)
    return dataclasses.field(default=default, metadata=bounds)


def dumps_toml(data: dict[str, Any]) -> str:
    """Serialize a nested dict of scalars/lists/tables to TOML (enough for resolved configs)."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items()) + " }"
        raise TypeError(f"cannot write {type(v).__name__} to TOML")

    def table(prefix: str, d: dict[str, Any]) -> None:
        simple = {
            k: v
            for k, v in d.items()
            if not isinstance(v, dict)
            and not (isinstance(v, list) and v and all(isinstance(x, dict) for x in v))
        }
        if prefix and simple:
            lines.append(f"[{prefix}]")
        for k, v in simple.items():
            lines.append(f"{k} = {scalar(v)}")
        if simple:
            lines.append("")
        for k, v in d.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                table(name, v)
            elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
                for item in v:
                    lines.append(f"[[{name}]]")
                    for ik, iv in item.items():
                        lines.append(f"{ik} = {scalar(iv)}")
                    lines.append("")

    table("", data)
    return "\n".join(lines)
