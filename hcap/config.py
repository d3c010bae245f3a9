"""Configuration: defaults live in dataclasses beside the code they configure (each with its
reason); a TOML file in ``configs/`` overrides any of them.

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Demo:
    ...     rounds: int = 3
    >>> load_config(Demo, None).rounds
    3
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import math
import os
import tokenize
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from hcap.errors import InputError

T = TypeVar("T")


MAX_TOML_BYTES = 4 * 1024 * 1024   # a settings file is a few kB


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    """The tables of a TOML file; InputError naming it when it is missing, too large, not text or not
    TOML (the parser's message says where, never what the file holds)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "config file not found" if not p.is_dir() else "is a folder, not a TOML file")
    if p.stat().st_size > MAX_TOML_BYTES:
        raise InputError(p, f"too large for a TOML settings file ({p.stat().st_size / 2**20:.0f} MiB)")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(p, "not a TOML file (not UTF-8 text)") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(p, f"invalid TOML ({exc})") from None


def load_config(cls: type[T], path: str | os.PathLike | None, section: str | None = None,
                ranges: dict[str, tuple[float | None, float | None]] | None = None, **overrides: Any) -> T:
    """Build config dataclass ``cls`` from its defaults, a TOML file (optionally one table of it), and overrides.

    Unknown keys are an error naming the file and the key: a misspelt option must not be ignored.
    Each value must be of its field's type (an int, a float, a bool, a string, a list for a tuple,
    None where the field allows it; a float must be finite), and within ``ranges`` (key ->
    inclusive (low, high), None for no bound; nested keys dotted, ``"depth.scale_m"``).
    Nested dataclass fields are read from nested TOML tables.
    """
    data: dict[str, Any] = {}
    source = str(path) if path else "<defaults>"
    if path:
        data = read_toml(path)
        if section:
            data = data.get(section, {})
            if not isinstance(data, dict):
                raise InputError(source, f"'{section}' must be a table")
    data = {**data, **{k: v for k, v in overrides.items() if v is not None}}
    cfg = _build(cls, data, source)
    for key, (low, high) in (ranges or {}).items():
        v: Any = cfg
        for part in key.split("."):
            v = getattr(v, part)
        if (low is not None and v < low) or (high is not None and v > high):
            bounds = f">= {low}" if high is None else (f"<= {high}" if low is None else f"in [{low}, {high}]")
            raise InputError(source, f"option '{key}' must be {bounds}, got {v!r}")
    return cfg


_TYPE_NAMES = {bool: "true or false", int: "a whole number", float: "a number", str: "a string",
               tuple: "a list", list: "a list", dict: "a table"}


def _check_type(value: Any, hint: Any) -> str | None:
    """Why ``value`` (from TOML) is not of type ``hint`` (None: it is, or the hint is not checked)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        whys = [_check_type(value, a) for a in args if a is not type(None)]
        return None if any(w is None for w in whys) else whys[0]
    if origin is typing.Literal:
        allowed = typing.get_args(hint)
        return None if value in allowed else f"one of {', '.join(map(repr, allowed))}"
    base = origin or hint
    if base is bool:
        return None if isinstance(value, bool) else _TYPE_NAMES[bool]
    if base is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else _TYPE_NAMES[int]
    if base is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return _TYPE_NAMES[float]
        return None if math.isfinite(value) else "a finite number"
    if base is str:
        return None if isinstance(value, str) else _TYPE_NAMES[str]
    if base in (tuple, list):
        return None if isinstance(value, (list, tuple)) else _TYPE_NAMES[base]
    return None


def _short(value: Any, limit: int = 40) -> str:
    r = repr(value)
    return r if len(r) <= limit else r[:limit] + "..."


def _build(cls: type[T], data: dict[str, Any], source: str, prefix: str = "") -> T:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    try:
        hints = typing.get_type_hints(cls)
    except Exception:   # noqa: BLE001 - an annotation that cannot be resolved is not checked
        hints = {}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise InputError(source, f"unknown option '{prefix}{unknown[0]}' (known: {', '.join(sorted(fields))})")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)  # type: ignore[misc]
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            kwargs[name] = _build(type(default), value, source, prefix=f"{prefix}{name}.")
        elif dataclasses.is_dataclass(default):
            raise InputError(source, f"option '{prefix}{name}' must be a table")
        else:
            want = _check_type(value, hints.get(name)) if name in hints else None
            if want is not None:
                raise InputError(source, f"option '{prefix}{name}' must be {want}, got {_short(value)}")
            if hints.get(name) is float and isinstance(value, int):
                value = float(value)
            if isinstance(default, tuple) and isinstance(value, list):
                value = tuple(value)
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"invalid option{' in ' + prefix.rstrip('.') if prefix else ''}: {str(exc)[:160]}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as a plain dict (for writing next to results)."""
    return dataclasses.asdict(cfg)


# -- the TOML files in configs/, generated from the dataclasses -----------------------------------
def _field_comments(cls: type) -> dict[str, list[str]]:
    """Each field's comment in the class's source: the ``#`` lines just above it, else its trailing
    comment."""
    src = inspect.getsource(cls)
    lines = src.splitlines()
    out: dict[str, list[str]] = {}
    names = {f.name for f in dataclasses.fields(cls)}
    trailing = {tok.start[0]: tok.string.lstrip("#").strip()
                for tok in tokenize.generate_tokens(io.StringIO(src).readline) if tok.type == tokenize.COMMENT}
    for i, line in enumerate(lines):
        stripped = line.strip()
        name = stripped.split(":", 1)[0].strip()
        if name not in names or ":" not in stripped or stripped.startswith("#"):
            continue
        above = []
        j = i - 1
        while j >= 0 and lines[j].strip().startswith("#"):
            above.insert(0, lines[j].strip().lstrip("#").strip())
            j -= 1
        if i + 1 in trailing and not lines[i].strip().startswith("#"):
            above = above or [trailing[i + 1]]
        out.setdefault(name, above)
    return out


def _toml_value(v: Any) -> str | None:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not isinstance(v, float) or v == v else "nan"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (tuple, list)):
        items = [_toml_value(x) for x in v]
        return None if any(x is None for x in items) else "[" + ", ".join(items) + "]"
    return None


def config_toml(cfg: Any, table: str = "") -> str:
    """A config dataclass instance as TOML: every field with its value and its comment from the
    source, nested dataclasses as tables (``[table.sub]``).  Fields whose default is None (TOML has
    no null) are listed commented out."""
    comments = _field_comments(type(cfg))
    plain, nested = [], []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            nested.append((f.name, v))
            continue
        text = _toml_value(v)
        for c in comments.get(f.name, []):
            plain.append(f"# {c}" if c else "#")
        plain.append(f"{f.name} = {text}" if text is not None else f"# {f.name} = (unset)")
    out = ([f"[{table}]"] if table and plain else []) + plain
    for name, sub in nested:
        out += ["", *(f"# {c}" for c in comments.get(name, []))]
        out.append(config_toml(sub, f"{table}.{name}" if table else name))
    return "\n".join(out)
