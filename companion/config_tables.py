"""Reading typed values out of parsed TOML tables, with errors that name the offending key.

Every loader in the project (airframe, scenario, service config) goes through these, so a bad
file always fails the same way: a ConfigError whose message starts with the dotted key path.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or physically impossible."""


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a syntax error becomes a ConfigError naming the file and position."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc


def parse_toml(text: str, origin: str = "<string>") -> dict[str, Any]:
    """Parse TOML text; a syntax error becomes a ConfigError naming ``origin``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{origin}: not valid TOML: {exc}") from exc


def _key(section: str, key: str) -> str:
    return f"{section}.{key}" if section else key


def reject_unknown(table: Mapping[str, Any], allowed: Iterable[str], section: str) -> None:
    """Raise on any key of ``table`` not in ``allowed``, listing the keys that are accepted."""
    allowed = set(allowed)
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(
            f"{_key(section, unknown[0])}: unknown key (accepted here: {', '.join(sorted(allowed))})"
        )


def subtable(table: Mapping[str, Any], key: str, section: str) -> Mapping[str, Any]:
    """The table under ``key``, or an empty one if absent."""
    value = table.get(key, {})
    if not isinstance(value, Mapping):
        raise ConfigError(f"{_key(section, key)}: must be a table, got {type(value).__name__}")
    return value


def number(
    table: Mapping[str, Any],
    key: str,
    section: str,
    default: float | None = None,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    exclusive_minimum: bool = False,
) -> float:
    """A finite real number, optionally bounded; ``default`` None means the key is required."""
    if key not in table:
        if default is None:
            raise ConfigError(f"{_key(section, key)}: required")
        return float(default)
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{_key(section, key)}: must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{_key(section, key)}: must be finite, got {value!r}")
    if minimum is not None and (value < minimum or (exclusive_minimum and value == minimum)):
        relation = ">" if exclusive_minimum else ">="
        raise ConfigError(f"{_key(section, key)}: must be {relation} {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{_key(section, key)}: must be <= {maximum}, got {value}")
    return value


def vector(
    table: Mapping[str, Any],
    key: str,
    section: str,
    default: Iterable[float] | None = None,
    *,
    length: int = 3,
    minimum: float | None = None,
) -> np.ndarray:
    """A list of ``length`` finite numbers (each >= ``minimum`` if given) as a float array."""
    import numpy as np  # here: `companion run` reads ConfigError from this module before numpy is loaded

    if key not in table:
        if default is None:
            raise ConfigError(f"{_key(section, key)}: required")
        return np.array(list(default), dtype=float)
    value = table[key]
    if not isinstance(value, list) or len(value) != length:
        raise ConfigError(f"{_key(section, key)}: must be a list of {length} numbers, got {value!r}")
    out = np.empty(length)
    for i, item in enumerate(value):
        if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
            raise ConfigError(f"{_key(section, key)}[{i}]: must be a finite number, got {item!r}")
        if minimum is not None and item < minimum:
            raise ConfigError(f"{_key(section, key)}[{i}]: must be >= {minimum}, got {item}")
        out[i] = item
    return out


def matrix3(table: Mapping[str, Any], key: str, section: str, default: np.ndarray) -> np.ndarray:
    """A 3x3 matrix given as three rows, or a diagonal given as three numbers."""
    import numpy as np

    if key not in table:
        return np.array(default, dtype=float)
    value = table[key]
    if isinstance(value, list) and len(value) == 3 and all(isinstance(v, list) for v in value):
        rows = [vector({key: row}, key, f"{_key(section, key)}[{i}]") for i, row in enumerate(value)]
        return np.array(rows)
    return np.diag(vector(table, key, section))


def string(
    table: Mapping[str, Any], key: str, section: str, default: str | None = None,
    choices: Iterable[str] | None = None,
) -> str:
    """A string, optionally one of ``choices``."""
    if key not in table:
        if default is None:
            raise ConfigError(f"{_key(section, key)}: required")
        return default
    value = table[key]
    if not isinstance(value, str):
        raise ConfigError(f"{_key(section, key)}: must be a string, got {value!r}")
    if choices is not None and value not in set(choices):
        raise ConfigError(f"{_key(section, key)}: must be one of {', '.join(choices)}, got {value!r}")
    return value


def boolean(table: Mapping[str, Any], key: str, section: str, default: bool) -> bool:
    """A true/false value."""
    value = table.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(f"{_key(section, key)}: must be true or false, got {value!r}")
    return value
