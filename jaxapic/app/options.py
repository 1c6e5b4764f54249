"""Typed, documented options and the checks that turn bad values into errors naming the key.

Config sections (``config.py``) and scene parameters (``scenes.py``) are both declared as
`Option`s; `check_option` validates one value and returns it normalised (lists become tuples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


class ConfigError(ValueError):
    """A configuration key has a bad value; the message names the key and what is allowed."""


KIND_DESCRIPTION = {
    "str": "a string",
    "int": "an integer",
    "float": "a number",
    "bool": "true or false",
    "vector": "a list of d numbers (d = grid dimension)",
    "int_vector": "a list of 2 or 3 integers",
    "scalar_or_vector": "a number (2D) or a list of 3 numbers (3D)",
    "float_or_auto": 'a number or "auto"',
}


@dataclass(frozen=True)
class Option:
    """One configuration key.

    Attributes:
        default: value when absent; None means "derived from other keys" (see ``doc``).
        kind: one of KIND_DESCRIPTION.
        doc: one line for the config reference (docs/config.md) and error messages.
        choices: allowed values of a "str" option.
        minimum / maximum: inclusive bounds of a number; ``positive`` requires > 0; ``interval``
            an open interval (lo, hi).
        required: the key must be given.
        traced: the value only enters the run through arrays (a parameter leaf, dt or an initial
            velocity), so sweeps batch over it and ``jaxapic grad --wrt`` differentiates by it.
    """

    default: Any
    kind: str
    doc: str
    choices: tuple | None = None
    minimum: float | None = None
    maximum: float | None = None
    positive: bool = False
    interval: tuple[float, float] | None = None
    required: bool = False
    traced: bool = False


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _bad(key: str, value, allowed: str) -> ConfigError:
    shown = f'"{value}"' if isinstance(value, str) else repr(value)
    return ConfigError(f"{key} = {shown}: expected {allowed}")


def _check_number(key, value, opt: Option, allowed: str):
    if not _is_number(value) or not math.isfinite(value):
        raise _bad(key, value, allowed)
    if opt.positive and value <= 0:
        raise _bad(key, value, f"{allowed} > 0")
    if opt.minimum is not None and value < opt.minimum:
        raise _bad(key, value, f"{allowed} >= {opt.minimum}")
    if opt.maximum is not None and value > opt.maximum:
        raise _bad(key, value, f"{allowed} <= {opt.maximum}")
    if opt.interval is not None and not opt.interval[0] < value < opt.interval[1]:
        raise _bad(key, value, f"{allowed} in ({opt.interval[0]:g}, {opt.interval[1]:g}), open")
    return value


def check_option(key: str, value, opt: Option, ndim: int | None = None):
    """Validate `value` for option `opt` at dotted `key`; return it normalised or raise."""
    allowed = KIND_DESCRIPTION[opt.kind]
    if opt.kind == "str":
        if not isinstance(value, str):
            raise _bad(key, value, allowed)
        if opt.choices is not None and value not in opt.choices:
            raise _bad(key, value, "one of " + ", ".join(f'"{c}"' for c in opt.choices))
        return value
    if opt.kind == "bool":
        if not isinstance(value, bool):
            raise _bad(key, value, allowed)
        return value
    if opt.kind == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise _bad(key, value, allowed)
        return _check_number(key, value, opt, allowed)
    if opt.kind == "float_or_auto" and value == "auto":
        return value
    if opt.kind in ("float", "float_or_auto"):
        return float(_check_number(key, value, opt, allowed))
    if opt.kind == "int_vector":
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value
        ):
            raise _bad(key, value, allowed)
        return tuple(value)
    if opt.kind == "scalar_or_vector" and _is_number(value):
        if ndim == 3:
            return (0.0, 0.0, float(_check_number(key, value, opt, allowed)))
        return float(_check_number(key, value, opt, allowed))
    # vector, or the vector form of scalar_or_vector
    want = 3 if opt.kind == "scalar_or_vector" else ndim
    if opt.kind == "scalar_or_vector" and ndim == 2:
        raise _bad(key, value, "a number (the angular velocity of a 2D grid is a scalar)")
    if not isinstance(value, (list, tuple)) or not all(_is_number(v) for v in value):
        raise _bad(key, value, allowed)
    if want is not None and len(value) != want:
        raise _bad(key, value, f"a list of {want} numbers (the grid is {ndim}D)")
    for v in value:
        _check_number(key, v, Option(None, "float", "", positive=opt.positive), "finite numbers")
    return tuple(float(v) for v in value)


def check_table(prefix: str, table: dict, options: dict[str, Option], ndim: int | None = None,
                context: str = "") -> dict:
    """Validate a TOML table against `options`: unknown keys and missing required keys are
    errors. Returns {name: normalised value or default}."""
    if not isinstance(table, dict):
        raise ConfigError(f"{prefix} must be a table, got {table!r}")
    unknown = sorted(set(table) - set(options))
    if unknown:
        allowed = ", ".join(options) or "(none)"
        raise ConfigError(
            f"{prefix}.{unknown[0]}: unknown key{context}; allowed keys in [{prefix}]: {allowed}"
        )
    out = {}
    for name, opt in options.items():
        key = f"{prefix}.{name}"
        if name in table:
            out[name] = check_option(key, table[name], opt, ndim)
        elif opt.required:
            raise ConfigError(f"{key} is required{context}: {opt.doc}")
        else:  # defaults are valid values; normalise them too (e.g. a scalar spin in 3D)
            out[name] = None if opt.default is None else check_option(key, opt.default, opt, ndim)
    return out


def name_list(key: str, text: str, allowed) -> list[str]:
    """The comma-separated names of `text` (e.g. an experiment's ``--schemes pic,apic``), each one of
    `allowed`; raises ConfigError naming `key` and the allowed names."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise _bad(key, text, f"comma-separated names from {', '.join(allowed)}")
    return names
