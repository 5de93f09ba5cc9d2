"""`--option KEY=VALUE` items, as `mvcap process` and `mvcap simulate` pass them to the tracker and the
measurement scripts in `bench/` to the stages they compare."""

from __future__ import annotations

import json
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
