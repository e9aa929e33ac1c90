"""The checks every config section runs at construction, and the error they raise."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from distinajax.errors import UsageError


class ConfigError(UsageError, ValueError):
    """A configuration value is unknown or invalid; the message lists valid choices."""


def check_choice(section: str, name: str, value: Any, choices: Sequence[Any]) -> None:
    if value not in choices:
        raise ConfigError(
            f"{section}.{name}={value!r} is not valid; choose one of {list(choices)}"
        )


def check_range(section: str, obj: Any, rules: Mapping[str, str]) -> None:
    """rules: field -> one of '>0', '>=0', '>=1', '[0,1]', '(0,1]', '(0,1)', applied to a
    number or to every element of a tuple. The message names the field and the range.
    First, any float of `obj` that is not finite is an error, ruled or not (every section
    calls this): `inf` passes '>0' and would train on, `nan` fails every rule unclearly."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if any(isinstance(v, float) and not math.isfinite(v)
               for v in (value if isinstance(value, tuple) else (value,))):
            raise ConfigError(f"{section}.{f.name}={value!r} is not a finite number; give a "
                              "finite value")
    tests: dict[str, Callable[[float], bool]] = {
        ">0": lambda v: v > 0, ">=0": lambda v: v >= 0, ">=1": lambda v: v >= 1,
        "[0,1]": lambda v: 0 <= v <= 1, "(0,1]": lambda v: 0 < v <= 1,
        "(0,1)": lambda v: 0 < v < 1,
    }
    for name, rule in rules.items():
        value = getattr(obj, name)
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v \
                    or not tests[rule](v):
                raise ConfigError(f"{section}.{name}={value!r} is out of range: must be {rule}"
                                  + (" (each value)" if isinstance(value, tuple) else ""))
