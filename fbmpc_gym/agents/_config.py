"""Validation shared by the agents' frozen configuration dataclasses."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


def check_nonnegative_fields(config: Any, skip: tuple[str, ...] = ()) -> None:
    """Raise unless every field (or every entry of a tuple field) is a finite real >= 0.

    :param config: a dataclass instance. :param skip: field names not to check (flags).
    :raises TypeError: for a non-number (bools are not numbers here).
    :raises ValueError: for a negative, NaN or infinite value, naming the field.
    """
    for field in dataclasses.fields(config):
        if field.name in skip:
            continue
        value = getattr(config, field.name)
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{field.name} must be a real number, got {value!r}")
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{field.name} must be finite and >= 0, got {value}")
