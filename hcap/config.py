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
