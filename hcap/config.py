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
import os
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from hcap.errors import InputError

T = TypeVar("T")


def read_toml(path: str | os.PathLike) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "config file not found")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise InputError(p, f"invalid TOML ({exc})") from None


def load_config(cls: type[T], path: str | os.PathLike | None, section: str | None = None, **overrides: Any) -> T:
    """Build config dataclass ``cls`` from its defaults, a TOML file (optionally one table of it), and overrides.

    Unknown keys are an error naming the file and the key: a misspelt option must not be ignored.
    Nested dataclass fields are read from nested TOML tables.
    """
    data: dict[str, Any] = {}
    source = str(path) if path else "<defaults>"
    if path:
        data = read_toml(path)
        if section:
            data = data.get(section, {})
    data = {**data, **{k: v for k, v in overrides.items() if v is not None}}
    return _build(cls, data, source)


def _build(cls: type[T], data: dict[str, Any], source: str, prefix: str = "") -> T:
    fields = {f.name: f for f in dataclasses.fields(cls)}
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
        else:
            if isinstance(default, tuple) and isinstance(value, list):
                value = tuple(value)
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"invalid option: {exc}") from None


def to_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as a plain dict (for writing next to results)."""
    return dataclasses.asdict(cfg)


# -- the TOML files in configs/, generated from the dataclasses -----------------------------------
def _field_comments(cls: type) -> dict[str, list[str]]:
    """Each field's comment in the class's source: the ``#`` lines just above it, else its trailing
    comment."""
    import inspect
    import io
    import tokenize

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
