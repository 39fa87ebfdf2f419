"""One declarative config system for every command: typed keys, load, merge, validate, write TOML.

A command declares its schema as a :class:`Table` of typed keys (:class:`Int`, :class:`Float`,
:class:`Bool`, :class:`Str`, :class:`OneOf`, :class:`List`, :class:`FreeTable`, nested
:class:`Table`\\ s and :class:`TableList` for TOML arrays of tables). Each key has a default (or is
optional), a range or a set of choices, and a description. Then:

* :func:`load` reads a built-in config by name (``trajcert/configs/<command>/<name>.toml``), a
  ``.toml`` path or a dict, and merges it key by key onto the schema's defaults (:func:`merge`):
  an unknown key is a :class:`ConfigError` naming its dotted name and the known keys; arrays of
  tables and free tables replace the default as a whole;
* :func:`validate` checks every value against its key and returns the resolved config (nested
  dicts, every key present); every error names the key's dotted name (``attack.d_max[1]``,
  ``gate[0].radius``) and what was expected;
* :func:`dump_toml` writes a resolved config as TOML that :func:`load` reads back to the same dict.

Floats are finite unless a key allows infinity (``inf`` / ``nan`` are valid TOML and are refused
where they are meaningless: radii, sigmas, step sizes); integers must be TOML integers (``2.5`` and
``2.0`` are refused, never truncated) and booleans are not numbers.
"""

from __future__ import annotations

import copy
import importlib.resources
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Bool",
    "ConfigError",
    "Draws",
    "Float",
    "FreeTable",
    "Int",
    "Key",
    "List",
    "OneOf",
    "Str",
    "Table",
    "TableList",
    "builtin_names",
    "diff",
    "dump_toml",
    "load",
    "merge",
    "nest",
    "read_toml",
    "validate",
]

#: a key without a default that may be absent (left out of the resolved config)
OPTIONAL: Any = type("Optional", (), {"__repr__": lambda self: "OPTIONAL"})()


class ConfigError(ValueError):
    """A config that does not fit its schema; the message names the key's dotted name."""


def _name(where: str) -> str:
    return f"config key {where!r}" if where else "config"


def _fail(where: str, expected: str, value: Any) -> ConfigError:
    return ConfigError(f"{_name(where)}: expected {expected}, got {value!r} ({type(value).__name__})")


# ------------------------------------------------------------------------------------------ keys
@dataclass(frozen=True)
class Key:
    """One config key: its default and a check of a given value (``check`` returns the typed value)."""

    default: Any = OPTIONAL
    doc: str = field(default="", kw_only=True)

    def check(self, value: Any, where: str) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def expected(self) -> str:  # pragma: no cover - abstract
        raise NotImplementedError


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass(frozen=True, kw_only=True)
class Int(Key):
    """An integer (a TOML integer: floats such as 2.5 or 2.0 are refused) in ``[lo, hi]``."""

    lo: int | None = None
    hi: int | None = None

    def expected(self) -> str:
        if self.lo is not None and self.hi is not None:
            return f"an integer in [{self.lo}, {self.hi}]"
        if self.lo is not None:
            return f"an integer >= {self.lo}"
        return "an integer" if self.hi is None else f"an integer <= {self.hi}"

    def check(self, value: Any, where: str) -> int:
        ok = (
            _is_int(value) and (self.lo is None or value >= self.lo) and (self.hi is None or value <= self.hi)
        )
        if not ok:
            raise _fail(where, self.expected(), value)
        return int(value)


@dataclass(frozen=True, kw_only=True)
class Draws(Int):
    """A number of draws: an integer in ``[lo, hi]``, or the string ``"auto"`` (the sequential,
    anytime-valid certificates: as many draws as each scene needs)."""

    def expected(self) -> str:
        return super().expected() + ' or "auto"'

    def check(self, value: Any, where: str) -> int | str:  # type: ignore[override]
        if value == "auto":
            return "auto"
        if not _is_int(value):
            raise _fail(where, self.expected(), value)
        return super().check(value, where)


@dataclass(frozen=True, kw_only=True)
class Float(Key):
    """A number (integers are accepted and converted) with optional bounds.

    ``lo`` / ``hi``: bounds, exclusive where ``lo_open`` / ``hi_open``. NaN is always refused;
    +-inf only with ``allow_inf``.
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    allow_inf: bool = False

    def expected(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
        what = "a number" if self.allow_inf else "a finite number"
        return what + (" " + " and ".join(parts) if parts else "")

    def check(self, value: Any, where: str) -> float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise _fail(where, self.expected(), value)
        v = float(value)
        ok = not math.isnan(v) and (self.allow_inf or math.isfinite(v))
        if ok and self.lo is not None:
            ok = v > self.lo if self.lo_open else v >= self.lo
        if ok and self.hi is not None:
            ok = v < self.hi if self.hi_open else v <= self.hi
        if not ok:
            raise _fail(where, self.expected(), value)
        return v


@dataclass(frozen=True, kw_only=True)
class Bool(Key):
    """``true`` or ``false`` (not 0 / 1, not strings)."""

    def expected(self) -> str:
        return "true or false"

    def check(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool):
            raise _fail(where, self.expected(), value)
        return value


@dataclass(frozen=True, kw_only=True)
class Str(Key):
    """A string: one of ``choices`` if given, non-empty unless ``empty``, and ``test(value)`` if given
    (``what`` describes the accepted strings in errors)."""

    choices: tuple[str, ...] | None = None
    empty: bool = False
    test: Callable[[str], bool] | None = None
    what: str = ""

    def expected(self) -> str:
        if self.what:
            return self.what
        if self.choices is not None:
            return f"one of {list(self.choices)}"
        return "a string" if self.empty else "a non-empty string"

    def check(self, value: Any, where: str) -> str:
        ok = isinstance(value, str)
        ok = ok and (self.choices is None or value in self.choices)
        ok = ok and (self.empty or bool(value.strip()))
        ok = ok and (self.test is None or bool(self.test(value)))
        if not ok:
            raise _fail(where, self.expected(), value)
        return value


@dataclass(frozen=True, kw_only=True)
class OneOf(Key):
    """One of a fixed set of values of mixed types (e.g. ``1``, ``2`` or ``"unicycle"``); bools never
    match integers."""

    values: tuple[Any, ...] = ()

    def expected(self) -> str:
        return "one of " + ", ".join(repr(v) for v in self.values)

    def check(self, value: Any, where: str) -> Any:
        for v in self.values:
            if type(v) is type(value) and v == value:
                return value
        raise _fail(where, self.expected(), value)


@dataclass(frozen=True, kw_only=True)
class List(Key):
    """A list of items of one key type: at least ``min_len`` items (default 1: empty lists are
    refused), distinct unless ``distinct=False``, strictly increasing with ``increasing=True``."""

    item: Key = field(default_factory=lambda: Str())
    min_len: int = 1
    distinct: bool = True
    increasing: bool = False

    def expected(self) -> str:
        what = f"a list of {self.item.expected()}"
        if self.increasing:
            what = "an increasing " + what[2:]
        return what + (
            f" ({self.min_len} or more)" if self.min_len > 1 else " (not empty)" if self.min_len else ""
        )

    def check(self, value: Any, where: str) -> list:
        if not isinstance(value, list) or len(value) < self.min_len:
            raise _fail(where, self.expected(), value)
        out = [self.item.check(v, f"{where}[{i}]") for i, v in enumerate(value)]
        if self.distinct and len({repr(v) for v in out}) != len(out):
            raise ConfigError(f"{_name(where)}: expected distinct values, got {value!r}")
        if self.increasing and any(b <= a for a, b in zip(out, out[1:])):
            raise ConfigError(f"{_name(where)}: expected strictly increasing values, got {value!r}")
        return out


@dataclass(frozen=True, kw_only=True)
class FreeTable(Key):
    """A table of free keys (e.g. constructor keyword arguments), checked by its user; replaced as a
    whole when merged."""

    default: Any = field(default_factory=dict)

    def expected(self) -> str:
        return "a table"

    def check(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            raise _fail(where, self.expected() + f" [{where}]", value)
        return copy.deepcopy(value)


@dataclass(frozen=True, kw_only=True)
class Table(Key):
    """A table of named keys. ``extra``: the key type of names not in ``fields`` (None: unknown
    names are refused); ``extra_doc`` describes them in the error."""

    fields: Mapping[str, Key] = field(default_factory=dict)
    extra: Key | None = None
    extra_doc: str = ""

    def expected(self) -> str:
        return "a table"

    @property
    def default_value(self) -> dict:
        return defaults(self)

    def check(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            raise _fail(where, f"a table [{where}]" if where else "a table", value)
        self._refuse_unknown(value, where)
        out: dict[str, Any] = {}
        for name, key in self.fields.items():
            sub = f"{where}.{name}" if where else name
            if name in value:
                out[name] = key.check(value[name], sub)
            elif isinstance(key, Table):
                out[name] = key.check({}, sub)
            elif key.default is OPTIONAL:
                continue
            else:
                out[name] = key.check(copy.deepcopy(key.default), sub)
        for name in value:
            if name not in self.fields and self.extra is not None:
                out[name] = self.extra.check(value[name], f"{where}.{name}" if where else name)
        return out

    def _refuse_unknown(self, value: dict, where: str) -> None:
        if self.extra is not None:
            return
        unknown = [k for k in value if k not in self.fields]
        if unknown:
            name = f"{where}.{unknown[0]}" if where else unknown[0]
            raise ConfigError(
                f"unknown config key {name!r}; expected one of {sorted(self.fields)}"
                + (f" {self.extra_doc}" if self.extra_doc else "")
            )


@dataclass(frozen=True, kw_only=True)
class TableList(Key):
    """A TOML array of tables (``[[gate]]``) of one :class:`Table` schema; replaced as a whole when
    merged; at least ``min_len`` entries (default 1)."""

    item: Table = field(default_factory=Table)
    default: Any = field(default_factory=list)
    min_len: int = 1

    def expected(self) -> str:
        return f"an array of {self.min_len} or more tables" if self.min_len else "an array of tables"

    def check(self, value: Any, where: str) -> list:
        if not isinstance(value, list) or len(value) < self.min_len:
            raise _fail(where, self.expected() + f" ([[{where}]])", value)
        return [self.item.check(v, f"{where}[{i}]") for i, v in enumerate(value)]


# ------------------------------------------------------------------------------------------ merge
def defaults(schema: Table) -> dict[str, Any]:
    """The schema's defaults as nested dicts (optional keys without a default left out)."""
    out: dict[str, Any] = {}
    for name, key in schema.fields.items():
        if isinstance(key, Table):
            out[name] = defaults(key)
        elif key.default is not OPTIONAL:
            out[name] = copy.deepcopy(key.default)
    return out


def merge(schema: Table, base: Mapping[str, Any], user: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """``user`` merged key by key onto ``base`` (both raw dicts of ``schema``).

    Tables merge recursively; every other value (scalars, lists, free tables, arrays of tables)
    replaces the base's. An unknown key is a :class:`ConfigError` with its dotted name and the
    known keys; the result is not yet validated (see :func:`validate`).
    """
    if not isinstance(user, Mapping):
        raise _fail(where, f"a table [{where}]" if where else "a table", user)
    out = copy.deepcopy(dict(base))
    schema._refuse_unknown(dict(user), where)
    for name, value in user.items():
        sub = f"{where}.{name}" if where else name
        key = schema.fields.get(name, schema.extra)
        if isinstance(key, Table):
            if not isinstance(value, Mapping):
                raise _fail(sub, f"a table [{sub}]", value)
            out[name] = merge(
                key, out.get(name, {}) if isinstance(out.get(name), Mapping) else {}, value, sub
            )
        else:
            out[name] = copy.deepcopy(value)
    return out


def validate(schema: Table, raw: Mapping[str, Any]) -> dict[str, Any]:
    """Check ``raw`` against ``schema`` and fill in defaults; returns the resolved config."""
    return schema.check(dict(raw), "")


def nest(dotted: Mapping[str, Any]) -> dict[str, Any]:
    """``{"data.split": "none"}`` -> ``{"data": {"split": "none"}}`` (keys without dots stay)."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        *sections, last = key.split(".")
        table = out
        for s in sections:
            table = table.setdefault(s, {})
        table[last] = value
    return out


# ------------------------------------------------------------------------------------------ files
def builtin_names(command: str) -> list[str]:
    """The built-in config names of a command (``trajcert/configs/<command>/*.toml``)."""
    root = importlib.resources.files("trajcert") / "configs" / command
    if not root.is_dir():
        return []
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def read_toml(source: str | os.PathLike, command: str) -> dict[str, Any]:
    """Parse a built-in config name of ``command`` or a ``.toml`` path (ConfigError otherwise)."""
    text = str(source)
    path = Path(text)
    if path.suffix == ".toml" or path.exists() or os.sep in text:
        if not path.is_file():
            raise ConfigError(f"config file {text!r} not found")
        body, where = path.read_text(encoding="utf-8"), text
    else:
        names = builtin_names(command)
        if text not in names:
            raise ConfigError(f"unknown config {text!r}: expected a .toml file or one of {names}")
        res = importlib.resources.files("trajcert") / "configs" / command / f"{text}.toml"
        body, where = res.read_text(encoding="utf-8"), f"{command}/{text}.toml"
    try:
        return tomllib.loads(body)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {where}: not valid TOML: {exc}") from None


def load(
    schema: Table,
    source: str | os.PathLike | Mapping[str, Any] | None = None,
    *,
    command: str,
    overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Defaults of ``schema`` <- ``source`` <- ``overrides``, merged key by key, then validated.

    ``source``: a built-in name of ``command`` (``trajcert/configs/<command>/<name>.toml``), a
    ``.toml`` path, an already parsed dict, or None (the defaults). ``overrides``: a nested dict or
    dotted keys (``{"data.split": "none"}``). Raises :class:`ConfigError` naming the key.
    """
    if source is None:
        user: Mapping[str, Any] = {}
    elif isinstance(source, Mapping):
        user = source
    else:
        user = read_toml(source, command)
    cfg = merge(schema, defaults(schema), user)
    if overrides:
        cfg = merge(schema, cfg, nest(overrides))
    return validate(schema, cfg)


def diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The dotted keys where two configs differ, as ``"key: old -> new"`` lines (sorted by key)."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            out += diff(a.get(k), b.get(k), f"{prefix}.{k}" if prefix else str(k))
        return out
    return [] if a == b else [f"{prefix}: {a!r} -> {b!r}"]


# ------------------------------------------------------------------------------------------ TOML
def _toml_key(k: str) -> str:
    return k if k and k.replace("_", "").replace("-", "").isalnum() and k.isascii() else _toml_str(k)


def _toml_str(s: str) -> str:
    out = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return '"' + out.replace("\r", "\\r") + '"'


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            raise ConfigError(f"{_name(where)}: cannot write NaN to a config")
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, f"{where}[{i}]") for i, x in enumerate(v)) + "]"
    if isinstance(v, Mapping):
        return (
            "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x, f'{where}.{k}')}" for k, x in v.items()) + "}"
        )
    raise ConfigError(f"{_name(where)}: cannot write {type(v).__name__} to TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _emit(d: Mapping[str, Any], prefix: str, lines: list[str], header: str | None) -> None:
    scalars = {k: v for k, v in d.items() if not isinstance(v, Mapping) and not _is_table_list(v)}
    tables = {k: v for k, v in d.items() if isinstance(v, Mapping)}
    arrays = {k: v for k, v in d.items() if _is_table_list(v)}
    if header is not None and (scalars or not (tables or arrays)):
        lines.append("")
        lines.append(header)
    for k, v in scalars.items():
        lines.append(f"{_toml_key(k)} = {_toml_value(v, f'{prefix}.{k}' if prefix else k)}")
    for k, v in tables.items():
        name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
        _emit(v, name, lines, f"[{name}]")
    for k, v in arrays.items():
        name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
        for item in v:
            lines.append("")
            lines.append(f"[[{name}]]")
            _emit(item, name, lines, None)


def dump_toml(config: Mapping[str, Any], comment: str | Sequence[str] = ()) -> str:
    """A resolved config as TOML (nested tables, arrays of tables, lists, str/int/float/bool).

    :func:`load` of the text gives back ``config``. ``comment``: lines written first as ``# ...``.
    NaN (never a valid config value) is a :class:`ConfigError`.
    """
    lines = [f"# {c}" for c in ([comment] if isinstance(comment, str) else comment)]
    body: list[str] = []
    _emit(config, "", body, None)
    return "\n".join(lines + body).strip("\n") + "\n" if (lines or body) else ""
