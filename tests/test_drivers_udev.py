"""The shipped udev rule parses as udev rules (key, operator, quoted value) and names mvcap's stable links."""

from __future__ import annotations

import re
from pathlib import Path

RULES = Path(__file__).resolve().parents[1] / "systemd" / "99-mvcap-cameras.rules"
_PAIR = re.compile(r'^\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*$')
_MATCH_KEYS = {"SUBSYSTEM", "KERNEL", "ACTION", "ATTR", "ATTRS", "ENV", "DRIVERS"}
_ASSIGN_KEYS = {"SYMLINK", "GROUP", "MODE", "OWNER", "TAG", "ENV"}


def test_udev_rule_lines_are_well_formed() -> None:
    links = []
    for line in RULES.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        for pair in line.split(","):
            m = _PAIR.match(pair)
            assert m, f"not a udev key/value: {pair!r}"
            key, op, value = m.groups()
            base = key.split("{")[0]
            if op in ("==", "!="):
                assert base in _MATCH_KEYS, key
            else:
                assert base in _ASSIGN_KEYS, key
            if base == "SYMLINK":
                links.append(value)
    assert {"mvcap/cam-a", "mvcap/cam-b", "mvcap/trigger"} <= set(links)
