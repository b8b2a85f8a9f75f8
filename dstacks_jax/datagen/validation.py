"""Checks shared by the dataset generators' settings: their fields in a ConfigDict, value checks."""

from __future__ import annotations

import dataclasses
from typing import Any

PHYSICS_CHOICES = ("cpu", "mjx")
# Keys an experiment ConfigDict may carry beside the generator's own fields.
_NON_GENERATOR_KEYS = ("output", "generator")


def generator_fields(cls: type, cfg: Any, label: str) -> dict[str, Any]:
    """The fields of generator config dataclass `cls` in a ConfigDict or mapping: 'output' /
    'generator' dropped, any other key `cls` lacks a ValueError naming it."""
    values = dict(cfg.to_dict() if hasattr(cfg, "to_dict") else cfg)
    for key in _NON_GENERATOR_KEYS:
        values.pop(key, None)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown {label} generator config field(s) {unknown}; "
                         f"known: {sorted(known)}")
    return values


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")


def check_int(name: str, value: Any, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
