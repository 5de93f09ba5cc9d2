"""The `--option KEY=VALUE` arguments that `mvcap process` and `mvcap simulate` pass to the tracker."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterable
from typing import Any

from mvcap.errors import ConfigError


def parse_options(items: Iterable[str]) -> dict[str, Any]:
    """`KEY=VALUE` items as a dict; a VALUE that parses as JSON is that value (30 → int), else the string."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"--option {item!r}: expected KEY=VALUE, e.g. eps1_mm=30")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def positive_int(text: str) -> int:
    """argparse type: an integer ≥ 1 (a count of frames, markers, ...)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (a rate in Hz, a gate in mm, ...)."""
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number above 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number ≥ 0."""
    value = float(text)
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer ≥ 0 (0 often meaning "all")."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value
