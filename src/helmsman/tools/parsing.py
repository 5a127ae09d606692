"""Settings written as text: seed lists, ``key=value`` pairs, and values read as a field's type.

``helmsman sweep``, ``helmsman tune`` and their Python functions take settings as text
(``--grid lr=3e-4,1e-3``, ``--set hidden=64x64``, ``--space batch_size=choice:64,256``); each
value is read as the annotation of the config field it sets (``int | None``, ``tuple[int, ...]``,
a ``Literal``), with one clear sentence when it cannot be.
"""

from __future__ import annotations

import types
import typing
from typing import Any, Literal

from helmsman.errors import HelmsmanError


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0-9"``, ``"0,3,5"`` or ``"0-4,10"`` as a tuple of distinct non-negative ints."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            seeds.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    except ValueError:
        raise HelmsmanError(
            f"cannot read seeds {text!r}; write a range like 0-9 or a list like 0,3,5."
        ) from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise HelmsmanError(f"seeds {text!r} must name distinct non-negative seeds, like 0-9.")
    return tuple(seeds)


def split_values(text: str) -> list[str]:
    """Split on commas outside brackets: ``"(64,64),(256,256)"`` -> ``["(64,64)", "(256,256)"]``."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_assignment(text: str, flag: str) -> tuple[str, str]:
    """``"key=value"`` as ``(key, value)``, with a clear error naming ``flag``."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise HelmsmanError(f"cannot read {flag} {text!r}; write it as key=value.")
    return key.strip(), value.strip()


def parse_value(text: str, tp: Any, key: str) -> Any:
    """``text`` read as type ``tp`` (a config field's annotation), with a clear error."""
    try:
        return _parse(text.strip(), tp)
    except ValueError:
        args = typing.get_args(tp)
        literal = typing.get_origin(tp) is Literal
        choices = f" (one of {', '.join(map(str, args))})" if literal else ""
        raise HelmsmanError(
            f"cannot read {text!r} as {_type_name(tp)} for setting {key!r}{choices}."
        ) from None
    except TypeError:
        raise HelmsmanError(
            f"setting {key!r} has type {_type_name(tp)}, which a sweep cannot set from text."
        ) from None


def _parse(text: str, tp: Any) -> Any:
    """Raises ValueError for text that is not a ``tp``, TypeError for a type it cannot read."""
    origin, args, low = typing.get_origin(tp), typing.get_args(tp), text.lower()
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and low in ("none", "null"):
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _parse(text, arg)
            except ValueError:
                pass
        raise ValueError(text)
    if origin is Literal:
        for choice in args:
            if str(choice).lower() == low:
                return choice
        raise ValueError(text)
    if origin is tuple:  # 64x64, (64,64), [64, 64] or 64
        inner = text.strip("()[]").replace("x", ",").replace("X", ",")
        return tuple(_parse(p.strip(), args[0]) for p in inner.split(",") if p.strip())
    if tp is bool:
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ValueError(text)
    if tp is int:  # 100000, 100_000 or 1e5
        number = float(text)
        if not number.is_integer():
            raise ValueError(text)
        return int(number)
    if tp is float:
        return float(text)
    if tp is str:
        return text
    raise TypeError(tp)


def _type_name(tp: Any) -> str:
    plain = typing.get_origin(tp) is None and hasattr(tp, "__name__")
    return tp.__name__ if plain else str(tp).replace("typing.", "")


def coerce(value: Any, tp: Any, key: str) -> Any:
    """A value given in Python stays as it is (lists become tuples); text is parsed as ``tp``."""
    if isinstance(value, str) and tp is not str:
        return parse_value(value, tp, key)
    return tuple(value) if isinstance(value, list) else value


__all__ = ["coerce", "parse_assignment", "parse_seeds", "parse_value", "split_values"]
