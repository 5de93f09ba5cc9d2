"""The REST API fuzzed from outside: schemathesis against a real `mvcap run` (mock cameras, loopback, the token
set), generating requests from the server's own OpenAPI document, with every check on (no 5xx, every response
and status code as declared, invalid input refused, valid input accepted, the right 405 and `Allow`, ...),
a fixed seed and a bounded number of examples per operation."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.faultkit import TOKEN, mvcap_server, write_config

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

ST = Path(sys.executable).with_name("st")
SEED = 20261217
EXAMPLES_PER_OPERATION = 15
"""With the coverage and stateful phases, ~600 requests: ~40 s on the loaded 2-core machine."""
RUN_TIMEOUT_S = 300.0
CONFIG = """
# The one exception to schemathesis's defaults, and why: the document's bounds on exposure_us and gain_db are
# those of every camera backend together, and each camera checks its own narrower range (GET /cameras:
# setting_ranges) with a 422 naming the field and the range. A value valid for the document can be invalid for
# this camera, so a 422 there is the right answer to a schema-valid request.
[[operations]]
include-path = "/api/v1/cameras/{camera_id}"
include-method = "PATCH"
checks.positive_data_acceptance.expected-statuses = ["2XX", "401", "403", "404", "409", "422", "429", "5XX"]
"""


def test_schemathesis_finds_no_server_error_and_no_schema_mismatch(tmp_path: Path) -> None:
    assert ST.exists(), f"schemathesis is not installed in this venv ({ST}): pip install -e '.[dev]'"
    config = write_config(tmp_path)
    with mvcap_server(config) as server:
        (tmp_path / "schemathesis.toml").write_text(CONFIG)
        cmd = [
            str(ST),
            f"--config-file={tmp_path / 'schemathesis.toml'}",
            "run",
            f"{server.url}/openapi.json",
            "--checks=all",
            f"--max-examples={EXAMPLES_PER_OPERATION}",
            f"--seed={SEED}",
            "--workers=1",
            "--no-shrink",  # shrinking repeats requests; a failure is reported as found
            "--request-timeout=30",
            f"--header=Authorization: Bearer {TOKEN}",
            "--output-truncate=false",
        ]
        r = subprocess.run(
            cmd, cwd=tmp_path, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, check=False
        )
        alive = server.proc.poll() is None
    out = r.stdout + r.stderr
    failures = out[out.find("FAILURES") :] if "FAILURES" in out else out[-4000:]
    assert alive, f"mvcap run died under the fuzzer: {server.log_text()[-2000:]}"
    assert r.returncode == 0, f"schemathesis found problems:\n{failures[:12000]}"
    assert re.search(r"\d+ generated", out), out[-2000:]  # it did test something
