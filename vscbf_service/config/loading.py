"""Loading a configuration: TOML files (with ``extends``), walked field by field.

The loader walks the dataclass fields of :class:`~vscbf_service.config.schema.VscbfConfig`:
a key that no field declares, a value of the wrong type or shape, a gain matrix that is
not symmetric positive definite, or a bound box that does not contain its nominal value
is refused with a :class:`~vscbf_service.errors.ConfigError` that names the file and
the dotted key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

from vscbf_service.config.schema import (
    Gain,
    Interval,
    Intervals,
    IntList,
    LoadContext,
    StrList,
    Vector,
    VscbfConfig,
)
from vscbf_service.config.telemetry import TelemetryConfig
from vscbf_service.errors import ConfigError

__all__ = ["config_dir", "config_from_mapping", "load_config"]


def config_dir() -> Path:
    """The project's ``config/`` directory."""
    return Path(__file__).resolve().parents[2] / "config"  # vscbf_service/config/loading.py


def load_config(path: str | Path | None = None) -> VscbfConfig:
    """Load and validate a configuration file (default: ``config/core.toml``).

    A file may start from another: a top-level ``extends = "core.toml"`` (a path relative
    to the file) loads that one first and overrides it table by table, key by key.
    """
    path = Path(path) if path is not None else config_dir() / "core.toml"
    return config_from_mapping(_load_toml(path, ()), file=path)


def _load_toml(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as error:
        raise ConfigError("no such file", file=path) from error
    except IsADirectoryError as error:
        raise ConfigError("is a directory, not a TOML file", file=path) from error
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"not valid TOML: {error}", file=path) from error
    base = data.pop("extends", None)
    if base is None:
        return data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"must be a file name, got {base!r}", file=path, key="extends")
    base_path = (path.parent / base).resolve()
    if base_path in chain or base_path == path.resolve():
        raise ConfigError(f"extends {base!r} makes a cycle", file=path, key="extends")
    return _merge(_load_toml(base_path, (*chain, path.resolve())), data)


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def config_from_mapping(data: Mapping[str, Any], *, file: str | Path | None = None) -> VscbfConfig:
    """Build a validated :class:`VscbfConfig` from nested mappings (parsed TOML)."""
    return _build(VscbfConfig, data, "", LoadContext(file))


def _build(cls: type, data: Any, key: str, ctx: LoadContext) -> Any:
    where = key or "(top level)"
    if not isinstance(data, Mapping):
        raise ctx.error(where, f"must be a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        first = f"{key}.{unknown[0]}" if key else unknown[0]
        raise ctx.error(first, f"unknown key (known keys here: {', '.join(sorted(fields))})")
    values = {}
    for name, value in data.items():
        sub = f"{key}.{name}" if key else name
        values[name] = _convert(hints[name], fields[name], value, sub, ctx)
    obj = cls(**values)
    validate = getattr(obj, "_validate", None)
    if validate is not None:
        validate(ctx, key)
    return obj


def _number(value: Any, key: str, ctx: LoadContext) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ctx.error(key, f"must be a number, got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise ctx.error(key, f"must be finite, got {value}")
    return float(value)


def _convert(hint: Any, f: dataclasses.Field[Any], value: Any, key: str, ctx: LoadContext) -> Any:
    if hint is TelemetryConfig:  # validates itself (lists of endpoints and peers)
        return TelemetryConfig.from_mapping(value, file=ctx.file, section=key)
    if dataclasses.is_dataclass(hint):
        return _build(typing.cast(type, hint), value, key, ctx)
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise ctx.error(key, f"must be one of {', '.join(map(repr, choices))}, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ctx.error(key, f"must be true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(key, f"must be an integer, got {type(value).__name__} {value!r}")
        return value
    if hint is float:
        return _number(value, key, ctx)
    if hint is str:
        if not isinstance(value, str):
            raise ctx.error(key, f"must be a string, got {type(value).__name__} {value!r}")
        return value
    if hint == Interval:
        return _interval(value, key, ctx)
    if hint == Intervals:
        n = f.metadata["length"]
        if not isinstance(value, list) or len(value) != n:
            raise ctx.error(key, f"must be a list of {n} [lo, hi] pairs, got {value!r}")
        return tuple(_interval(v, f"{key}[{i}]", ctx) for i, v in enumerate(value))
    if hint == Gain:
        return _gain_value(value, f.metadata["size"], key, ctx)
    if hint == IntList:
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in value):
            raise ctx.error(key, f"must be a list of integers, got {value!r}")
        return tuple(value)
    if hint == StrList:
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ctx.error(key, f"must be a list of strings, got {value!r}")
        return tuple(value)
    if hint == Vector:
        n = f.metadata["length"]
        if not isinstance(value, list) or len(value) != n:
            raise ctx.error(key, f"must be a list of {n} numbers, got {value!r}")
        return tuple(_number(v, f"{key}[{i}]", ctx) for i, v in enumerate(value))
    raise TypeError(f"config field {key} has an unsupported annotation {hint!r}")  # pragma: no cover


def _interval(value: Any, key: str, ctx: LoadContext) -> Interval:
    if not isinstance(value, list) or len(value) != 2:
        raise ctx.error(key, f"must be an interval [lo, hi], got {value!r}")
    lo, hi = (_number(v, key, ctx) for v in value)
    if lo > hi:
        raise ctx.error(key, f"interval [{lo}, {hi}] has lo > hi")
    return (lo, hi)


def _gain_value(value: Any, n: int, key: str, ctx: LoadContext) -> Gain:
    if not isinstance(value, list) or len(value) != n:
        raise ctx.error(key, f"must be a {n}x{n} matrix or its diagonal ({n} numbers), got {value!r}")
    if all(not isinstance(v, list) for v in value):
        diag = [_number(v, f"{key}[{i}]", ctx) for i, v in enumerate(value)]
        matrix = np.diag(diag)
    else:
        rows = []
        for i, row in enumerate(value):
            if not isinstance(row, list) or len(row) != n:
                raise ctx.error(f"{key}[{i}]", f"must be a row of {n} numbers, got {row!r}")
            rows.append([_number(v, f"{key}[{i}][{j}]", ctx) for j, v in enumerate(row)])
        matrix = np.array(rows)
    if not np.allclose(matrix, matrix.T, rtol=1e-12, atol=0.0):
        raise ctx.error(key, "gain matrix must be symmetric")
    try:
        np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(matrix)
        raise ctx.error(
            key, f"gain matrix must be positive definite (smallest eigenvalue {eig.min():.3g})"
        ) from None
    return tuple(tuple(float(x) for x in row) for row in matrix)
