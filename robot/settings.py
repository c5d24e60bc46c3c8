"""The machinery under :mod:`robot.config`: TOML tables into frozen dataclasses and back.

A section is a frozen dataclass; each field's type says what TOML value it takes, and its
metadata (made by :func:`number`, :func:`pin`, :func:`choice`, :func:`pairs`, :func:`pair`)
says the rest: the range and unit of a number, that an integer is a GPIO pin or shown in
hex, the allowed strings, the shape of a list. Nothing here knows a section's name: the
rules live with the fields. Every problem is a :class:`ConfigError` naming the file, the
dotted key and what was expected, on one line.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import types
import typing
from collections.abc import Iterable
from dataclasses import field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin, get_type_hints

#: GPIO numbers (BCM) that exist on the 40-pin header.
GPIO_RANGE = (0, 27)
#: A configuration is a few kB; anything larger is something else.
MAX_CONFIG_BYTES = 1_000_000

Meta = typing.Mapping[str, Any]


class ConfigError(ValueError):
    """A configuration problem: ``file``, dotted ``key`` (may be empty) and what is wrong."""

    def __init__(self, file: str, key: str, message: str) -> None:
        self.file, self.key, self.message = file, key, message
        where = f"{file}: {key}: " if key else f"{file}: "
        # One line whatever the file's name or content holds.
        super().__init__((where + message).replace("\r", "\\r").replace("\n", "\\n"))


# ------------------------------------------------------------------------ declaring


def number(
    default: float | int | None, lo: float, hi: float, unit: str = "", hex: bool = False
) -> Any:
    """A number in [lo, hi] (``unit`` for the error text; ``hex``: shown as 0x62)."""
    return field(default=default, metadata={"lo": lo, "hi": hi, "unit": unit, "hex": hex})


def pin(default: int | None) -> Any:
    """A GPIO (BCM) number on the 40-pin header; None when the part is not wired."""
    return field(default=default, metadata={"lo": GPIO_RANGE[0], "hi": GPIO_RANGE[1], "pin": True})


def choice(default: str, choices: Iterable[str]) -> Any:
    """A string that must be one of ``choices`` (for a list of strings: each item)."""
    return field(default=default, metadata={"choices": tuple(choices)})


def choices(default: tuple[str, ...], allowed: Iterable[str], what: str) -> Any:
    """A list of strings, each one of ``allowed``; ``what`` names one in the error."""
    return field(default=default, metadata={"choices": tuple(allowed), "item": what})


def pairs(default: tuple[tuple[float, float], ...], what: str) -> Any:
    """A non-empty list of finite [x, y] pairs in metres; ``what`` names one."""
    return field(default=default, metadata={"shape": "pairs", "item": what})


def pair(default: tuple[float, float] | None) -> Any:
    """One finite [x, y] in metres."""
    return field(default=default, metadata={"shape": "pair"})


# ------------------------------------------------------------------------ reading


def read_small_file(path: Path, name: str) -> bytes:
    """The bytes of a regular file of at most :data:`MAX_CONFIG_BYTES`, checked before reading
    (``/dev/zero`` is endless, a FIFO would block, a directory cannot be read)."""
    try:
        # O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as stream:
            info = os.fstat(stream.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise ConfigError(name, "", "not a regular file")
            if info.st_size > MAX_CONFIG_BYTES:
                raise ConfigError(name, "", "larger than 1 MB: not a robotd configuration")
            raw: bytes = stream.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(name, "", "no such file") from None
    except IsADirectoryError:  # os.open takes a directory; the file object refuses it
        raise ConfigError(name, "", "not a regular file (a directory)") from None
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:  # it grew while being read
        raise ConfigError(name, "", "larger than 1 MB: not a robotd configuration")
    return raw


def build(cls: type[Any], data: Any, file: str, prefix: str = "") -> Any:
    """``cls`` (a dataclass of sections, or a section) from a TOML table, every value
    checked against its field's type and metadata; missing keys keep their defaults."""
    if not isinstance(data, dict):
        raise ConfigError(file, prefix.rstrip("."), f"expected a table [{prefix.rstrip('.')}]")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = prefix + _shown_key(unknown[0])
        kind = "section" if not prefix else "key"
        raise ConfigError(
            file, key, f"unknown {kind}; expected one of: {', '.join(sorted(fields))}"
        )
    values: dict[str, Any] = {}
    defaults = cls()
    for name, f in fields.items():
        if name not in data:
            continue
        key = prefix + name
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            # Sections with non-default defaults (pan, tilt) start from those.
            base = getattr(defaults, name)
            merged = {k.name: getattr(base, k.name) for k in dataclasses.fields(base)}
            built = build(type(base), data[name], file, key + ".")
            merged.update({k: getattr(built, k) for k in data[name]})
            values[name] = type(base)(**merged)
        else:
            values[name] = _value(hint, data[name], file, key, f.metadata)
    return cls(**values)


def _value(hint: Any, value: Any, file: str, key: str, meta: Meta) -> Any:
    origin = get_origin(hint)
    args = get_args(hint)
    if origin is Literal:
        if value not in args:
            allowed = ", ".join(repr(a) for a in args)
            raise ConfigError(file, key, f"expected one of {allowed}, got {_short(value)}")
        return value
    if origin in (types.UnionType, typing.Union):
        # Only `T | None` appears: TOML has no null, so absence already means None.
        inner = next(a for a in args if a is not type(None))
        return _value(inner, value, file, key, meta)
    shape = meta.get("shape")
    if shape == "pairs":
        if not isinstance(value, list) or not all(_is_pair(v) for v in value):
            raise ConfigError(
                file, key, f"expected a list of finite [x, y] pairs in metres, got {_short(value)}"
            )
        if not value:
            raise ConfigError(file, key, f"expected at least one [x, y] {meta['item']}")
        return tuple((float(a), float(b)) for a, b in value)
    if shape == "pair":
        if not _is_pair(value):
            raise ConfigError(file, key, f"expected finite [x, y] in metres, got {_short(value)}")
        return (float(value[0]), float(value[1]))
    if origin is tuple:  # a list of strings
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(file, key, f"expected a list of strings, got {_short(value)}")
        items: tuple[str, ...] = meta.get("choices") or ()
        for item in value if items else ():
            if item not in items:
                raise ConfigError(
                    file,
                    key,
                    f"unknown {meta['item']} {item!r}; expected any of: {', '.join(items)}",
                )
        return tuple(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"expected true or false, got {_short(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(
                file, key, f"expected an integer{_range_text(meta)}, got {_short(value)}"
            )
        _check_range(value, file, key, meta)
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(
                file, key, f"expected a number{_range_text(meta)}, got {_short(value)}"
            )
        if not finite(value):
            raise ConfigError(
                file, key, f"expected a finite number{_range_text(meta)}, got {_short(value)}"
            )
        _check_range(float(value), file, key, meta)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"expected a string, got {_short(value)}")
        words = meta.get("choices")
        if words is not None and value not in words:
            raise ConfigError(file, key, f"expected one of {', '.join(words)}, got {_short(value)}")
        return value
    raise TypeError(f"config key {key} has an unsupported type {hint!r}")  # pragma: no cover


def _is_pair(value: Any) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(finite(c) for c in value)


def _fmt(value: float, meta: Meta) -> str:
    if meta.get("hex"):
        return f"{int(value):#04x}"
    return f"{value:g}"


def _bounds(meta: Meta) -> str:
    """The allowed range as words ("0..27", "0.005..5 s"), "" when there is none."""
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is None or hi is None:
        return ""
    if meta.get("pin"):
        return f"{lo}..{hi}"
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    return f"{_fmt(lo, meta)}..{_fmt(hi, meta)}{unit}"


def _range_text(meta: Meta) -> str:
    bounds = _bounds(meta)
    if not bounds:
        return ""
    return f" GPIO number {bounds}" if meta.get("pin") else f" in {bounds}"


def _check_range(value: float, file: str, key: str, meta: Meta) -> None:
    lo, hi = meta.get("lo"), meta.get("hi")
    # Written as "not inside" so that NaN, which compares false with everything, is outside.
    if not ((lo is None or lo <= value) and (hi is None or value <= hi)):
        if isinstance(value, int) and abs(value) > 10**15:
            shown = f"an integer of {len(str(abs(value)))} digits"
        elif meta.get("hex"):
            shown = f"{value} ({int(value):#04x})"
        else:
            shown = f"{value:g}"
        expected = (
            f"a GPIO number {_bounds(meta)}" if meta.get("pin") else "a value" + _range_text(meta)
        )
        raise ConfigError(file, key, f"expected {expected}, got {shown}")


def finite(value: Any) -> bool:
    """A TOML number that is a finite float (not a bool, NaN, inf or a 400-digit integer)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _shown_key(key: str) -> str:
    """A key as the one error line can show it: control characters and quotes escaped."""
    if all(c.isalnum() or c in "_-" for c in key):
        return key
    return repr(key)


# ------------------------------------------------------------------------ writing


def to_toml(config: Any) -> str:
    """A dataclass of sections as TOML that :func:`build` reads back unchanged."""
    lines: list[str] = []
    for section in dataclasses.fields(config):
        value = getattr(config, section.name)
        lines.append(f"[{section.name}]")
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            if item is None:
                lines.append(f"# {f.name} = (not set)")
                continue
            lines.append(f"{f.name} = {_toml_scalar(item, f.metadata)}")
        lines.append("")
    return "\n".join(lines)


def _toml_scalar(value: Any, meta: Meta) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"{value:#04x}" if meta.get("hex") else str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(_toml_scalar(v, {}) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")  # pragma: no cover
