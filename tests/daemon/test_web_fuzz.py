"""Property-based fuzzing of the API from its own OpenAPI schema (schemathesis): no 5xx, answers as documented.

Valid and invalid requests (positive and negative generation) go to every operation with the token;
a recording may be started and stopped on the way. The endpoints that never end (the event stream,
the preview and the live audio) are exercised by test_web_api.py and tests/deploy/test_live.py instead.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from support import sim_recorder
from support import until as _until

from polyumi.daemon.config import WebSettings
from polyumi.daemon.recorder import Recorder
from polyumi.daemon.web.app import create_app

TOKEN = "fuzzing-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
MAX_EXAMPLES = 50  # per operation and mode: the whole file stays well under a minute
CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_schema_conformance]


@pytest.fixture(scope="module")
def recorder() -> Iterator[Recorder]:
    with tempfile.TemporaryDirectory(prefix="polyumi-fuzz-") as tmp:
        # The fuzzer generates its cases in this process: on a loaded 2-core machine that alone can hold the
        # camera thread back by the default 4 buffers (200 ms). With 1 s of buffers, a drop means a request
        # really stalled the frame path.
        rec = sim_recorder(Path(tmp), [b"\xff\xd8\xff\xd9"], camera_buffers=20)
        rec.start()
        assert _until(lambda: rec.latest_jpeg is not None, 5)
        try:
            yield rec
        finally:
            rec.shutdown()


@pytest.fixture(scope="module")
def web_schema(recorder: Recorder) -> Any:
    recorder.start_recording(task="seed")  # one finished session for the id-taking operations
    recorder.stop_recording()
    # The fuzzer sends wrong tokens too: a high limit keeps it from locking itself out.
    app = create_app(recorder, token=TOKEN, settings=WebSettings(auth_failures=1000), sim=True)
    return schemathesis.openapi.from_asgi("/openapi.json", app).exclude(path_regex="^/api/(events|preview|audio/live)$")


def _fuzzer(strategy: Any, label: str, calls: dict[str, int]) -> Any:
    @given(case=strategy)
    @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    def fuzz(case: Any) -> None:
        response = case.call_and_validate(headers=AUTH, checks=CHECKS)
        assert response.status_code < 500
        calls[label] = calls.get(label, 0) + 1

    return fuzz


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE], ids=lambda m: m.value)
def test_the_api_never_answers_5xx(web_schema: Any, recorder: Recorder, mode: GenerationMode) -> None:
    # schemathesis' pytest loader does not run on pytest 9 (it reads a private node attribute), so
    # each operation's strategy is driven by hypothesis here.
    operations = [result.ok() for result in web_schema.get_all_operations()]
    assert {op.path for op in operations} >= {"/api/status", "/api/sessions/{session_id}", "/api/recording/start"}
    calls: dict[str, int] = {}

    if mode is GenerationMode.NEGATIVE:  # only an operation that takes input can be sent invalid input
        paths = web_schema.raw_schema["paths"]
        operations = [op for op in operations if {"parameters", "requestBody"} & set(paths[op.path][op.method.lower()])]
    seed = recorder.status().last_session
    strategies = [(op, op.as_strategy(generation_mode=mode)) for op in operations]
    if mode is GenerationMode.POSITIVE:  # and the same operations on a session that exists
        strategies += [(op, op.as_strategy(generation_mode=mode, path_parameters={"session_id": seed}))
                       for op in operations if "{session_id}" in op.path]
    for operation, strategy in strategies:
        _fuzzer(strategy, operation.label, calls)()
    assert len(calls) == len(operations) and sum(calls.values()) >= len(operations) * 5, calls
    print(f"{mode.value}: {sum(calls.values())} requests over {len(calls)} operations", calls)
    assert _until(lambda: recorder.state != "finalizing", 30)  # a simulated press may still be stopping one
    status = recorder.status()
    assert status.dropped_frames == 0 and status.state in ("ready", "degraded", "recording"), status
