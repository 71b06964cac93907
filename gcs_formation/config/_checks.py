"""The checks every section parser uses: each raises one :class:`ConfigError` naming the file,
the key path and what was expected."""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs_formation.errors import ConfigError


class _Ctx:
    """Carries the file name so that every helper raises a fully qualified one-line error."""

    def __init__(self, file: str):
        self.file = file

    def fail(self, path: str, expected: str, got: Any) -> ConfigError:
        return ConfigError(f"expected {expected} (got {_show(got)})", file=self.file,
                           key_path=path or None)

    def fail_text(self, path: str, text: str) -> ConfigError:
        return ConfigError(text, file=self.file, key_path=path or None)


class _Raw(str):
    """A string shown verbatim in ``(got ...)`` (for counts and descriptions, not values)."""


def _show(value: Any) -> str:
    if isinstance(value, _Raw):
        return str(value)
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)} items"
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _mapping(ctx: _Ctx, value: Any, path: str, allowed: Sequence[str]) -> dict[str, Any]:
    """Check ``value`` is a mapping whose keys are all in ``allowed``; suggest on a typo."""
    if not isinstance(value, Mapping):
        raise ctx.fail(path, "a mapping", value)
    for key in value:
        if not isinstance(key, str) or key not in allowed:
            close = difflib.get_close_matches(str(key), list(allowed), n=1, cutoff=0.5)
            if close:
                text = f"expected a known key (got {str(key)!r}; did you mean {close[0]!r}?)"
            else:
                text = f"expected one of {', '.join(allowed)} (got {str(key)!r})"
            raise ctx.fail_text(_join(path, str(key)), text)
    return dict(value)


def _number(ctx: _Ctx, value: Any, path: str, *, minimum: float | None = None,
            strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ctx.fail(path, "a number", value)
    number = float(value)
    if not math.isfinite(number):
        raise ctx.fail(path, "a finite number", number)
    if minimum is not None:
        if strict and number <= minimum:
            raise ctx.fail(path, f"a number > {minimum:g}", value)
        if not strict and number < minimum:
            raise ctx.fail(path, f"a number >= {minimum:g}", value)
    return number


def _opt_number(ctx: _Ctx, value: Any, path: str, **kw: Any) -> float | None:
    return None if value is None else _number(ctx, value, path, **kw)


def _integer(ctx: _Ctx, value: Any, path: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ctx.fail(path, f"an integer in {lo}..{hi}", value)
    if not lo <= value <= hi:
        raise ctx.fail(path, f"an integer in {lo}..{hi}", value)
    return int(value)


def _boolean(ctx: _Ctx, value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise ctx.fail(path, "true or false", value)
    return value


def _string(ctx: _Ctx, value: Any, path: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ctx.fail(path, "a non-empty string", value)
    return value


def _choice(ctx: _Ctx, value: Any, path: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ctx.fail(path, f"one of {', '.join(choices)}", value)
    return value


def _vector(ctx: _Ctx, value: Any, path: str, length: int = 3) -> np.ndarray:
    if not isinstance(value, list | tuple):
        raise ctx.fail(path, f"a list of {length} numbers", value)
    if len(value) != length:
        raise ctx.fail(path, f"a list of {length} numbers", _Raw(f"{len(value)} items"))
    return np.array([_number(ctx, x, f"{path}[{k}]") for k, x in enumerate(value)], dtype=float)


def _list(ctx: _Ctx, value: Any, path: str) -> list[Any]:
    if not isinstance(value, list):
        raise ctx.fail(path, "a list", value)
    return value


def _path(ctx: _Ctx, value: Any, path: str) -> Path:
    """A file path from the flight file, relative to the flight file's folder."""
    text = _string(ctx, value, path)
    if "\0" in text:
        raise ctx.fail(path, "a file path", value)
    p = Path(text).expanduser()
    return p if p.is_absolute() else Path(ctx.file).parent / p
