"""The REST contract (issue 15 item 5): the OpenAPI document declares the Bearer token as a security scheme,
one error model on every error answer (422 included), readable operationIds and the codes each route may
answer; the WebSocket's messages match docs/live-message.schema.json; and a client generated from the document
by `openapi-python-client` (PyPI) drives a take."""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema_rs
import pytest
from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from appliance.config import parse_config
from mvcap.world.bodies import DRONE_MM
from web.app import create_app

TOKEN = "contract-token-1"
SCHEMA = Path(__file__).resolve().parents[1] / "docs" / "live-message.schema.json"


def _config(tmp_path: Path, **extra: Any) -> Any:
    return parse_config(
        {
            "rig": "paper",
            "scene": "drone",
            "cameras": [{"url": f"mock://paper/{i}"} for i in range(4)],
            "capture": {"fps_hz": 30.0, "workers": "threads"},
            "recording": {"folder": str(tmp_path / "takes"), "min_free_mb": 1.0},
            "server": {"token": TOKEN},
            "rigid_bodies": [{"name": "drone", "markers_mm": DRONE_MM.tolist()}],
            **extra,
        },
        "test",
    )


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(build_appliance(_config(tmp_path))), base_url="http://127.0.0.1") as c:
        yield c


def test_live_messages_match_the_documented_schema(client: TestClient) -> None:
    validator = jsonschema_rs.validator_for(json.loads(SCHEMA.read_text()))
    for url in ("ws://127.0.0.1/api/v1/live", "ws://127.0.0.1/api/v1/live?blobs=true&decimation=2"):
        with client.websocket_connect(url) as ws:
            msgs = [json.loads(ws.receive_text()) for _ in range(20)]
        for msg in msgs:
            errors = [e.message for e in validator.iter_errors(msg)]
            assert errors == [], errors
        assert any(m["markers"] for m in msgs) and all(m["bodies"] for m in msgs)
        assert ("blobs" in msgs[0]) == ("blobs=true" in url)
    # the schema is strict: an unknown field or a wrong type fails it
    bad = {**msgs[0], "extra": 1}
    assert not validator.is_valid(bad)
    assert not validator.is_valid({**msgs[0], "frame": "7"})


def _operations(doc: dict[str, Any]) -> Iterator[tuple[str, str, dict[str, Any]]]:
    for path, item in doc["paths"].items():
        for method, op in item.items():
            yield method, path, op


def test_openapi_declares_bearer_errors_and_readable_operation_ids(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    schemes = doc["components"]["securitySchemes"]
    assert any(s == {"type": "http", "scheme": "bearer", **s} for s in schemes.values())
    bearer = next(name for name, s in schemes.items() if s.get("scheme") == "bearer")
    ids = []
    for method, path, op in _operations(doc):
        ids.append(op["operationId"])
        assert "api_v1" not in op["operationId"] and op["operationId"].isidentifier(), op["operationId"]
        if method in ("post", "patch", "delete"):
            assert {bearer: []} in op.get("security", []), f"{method} {path}"
            assert "401" in op["responses"]
        for code, resp in op["responses"].items():
            if code.startswith(("4", "5")):
                ref = resp["content"]["application/json"]["schema"]["$ref"]
                assert ref == "#/components/schemas/ErrorOut", f"{method} {path} {code}"
    assert len(ids) == len(set(ids))
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    # the service errors that map to 503 / 504 are declared where they can happen
    ops = {(m, p): op for m, p, op in _operations(doc)}
    assert {"503", "504"} <= set(ops[("get", "/api/v1/cameras/{camera_id}/image")]["responses"])
    assert "503" in ops[("patch", "/api/v1/cameras/{camera_id}")]["responses"]
    assert "503" in ops[("post", "/api/v1/capture/start")]["responses"]


def test_a_422_answers_with_the_error_model(client: TestClient) -> None:
    r = client.post("/api/v1/recordings", json={"name": 5}, headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 422
    body = r.json()
    assert set(body) == {"detail"} and body["detail"][0]["loc"] == ["body", "name"]


def _generator() -> str:
    found = os.environ.get("MVCAP_OPENAPI_GENERATOR") or shutil.which("openapi-python-client")
    beside = Path(sys.executable).with_name("openapi-python-client")
    if found is None and beside.exists():
        found = str(beside)
    if found is None:
        pytest.skip("openapi-python-client is not installed (pip install openapi-python-client)")
    return found


@pytest.mark.slow
def test_a_generated_client_drives_a_take(client: TestClient, tmp_path: Path) -> None:
    """`openapi-python-client` turns /openapi.json into a package; its functions start, stop, get and list a
    take on the in-process app, and a call without the token gets the 401 as the error model."""
    spec = tmp_path / "openapi.json"
    spec.write_text(json.dumps(client.get("/openapi.json").json()))
    config = tmp_path / "gen.yaml"
    config.write_text("package_name_override: mvcap_client\npost_hooks: []\n")
    out = tmp_path / "mvcap-client"
    args = ["generate", "--path", str(spec), "--config", str(config), "--output-path", str(out)]
    proc = subprocess.run([_generator(), *args], capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    sys.path.insert(0, str(out))
    try:
        gen = importlib.import_module("mvcap_client")
        models = importlib.import_module("mvcap_client.models")
        start = importlib.import_module("mvcap_client.api.recordings.start_take")
        stop = importlib.import_module("mvcap_client.api.recordings.stop_take")
        get = importlib.import_module("mvcap_client.api.recordings.get_take")
        listing = importlib.import_module("mvcap_client.api.recordings.list_takes")
        authed = gen.AuthenticatedClient(base_url="http://127.0.0.1", token=TOKEN)
        # the in-process app (a TestClient is an httpx.Client), carrying the token as the generated client would
        headers = {"Authorization": f"Bearer {TOKEN}"}
        authed.set_httpx_client(TestClient(client.app, base_url="http://127.0.0.1", headers=headers))
        take = start.sync(client=authed, body=models.TakeIn(name="from the generated client"))
        assert isinstance(take, models.TakeOut) and take.state == "recording", take
        wait_s = 10.0
        while get.sync(take.id, client=authed).frames < 5 and wait_s > 0:
            time.sleep(0.1)
            wait_s -= 0.1
        stopped = stop.sync(take.id, client=authed, body={})
        assert isinstance(stopped, models.TakeOut) and stopped.state == "finished" and stopped.frames >= 5
        assert [t.id for t in listing.sync(client=authed)] == [take.id]
        anonymous = gen.Client(base_url="http://127.0.0.1")
        anonymous.set_httpx_client(TestClient(client.app, base_url="http://127.0.0.1"))
        denied = start.sync_detailed(client=anonymous, body=models.TakeIn(name="x"))
        assert denied.status_code == 401 and isinstance(denied.parsed, models.ErrorOut)
        assert "Bearer" in denied.parsed.detail
    finally:
        sys.path.remove(str(out))
        for name in [m for m in sys.modules if m == "mvcap_client" or m.startswith("mvcap_client.")]:
            del sys.modules[name]
