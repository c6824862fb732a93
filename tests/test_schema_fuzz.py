"""schemathesis against the live app's OpenAPI schema over real HTTP: no input gives a 500.

Every operation of ``/openapi.json`` gets generated requests, valid and invalid (wrong
types, missing and extra fields, huge and non-finite numbers, odd strings), with the
operator token so the mutating routes run their real code. Checks: no server error, and
documented responses match their schema.
"""

from __future__ import annotations

import json

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance

from server.app.api.app import create_app
from server.app.auth import TokenGuard
from server.app.recordings import RecordingManager
from server.app.session import Session
from server.app.sources.replay import ReplaySource
from server.sim.harness import serve
from server.sim.synthetic import corridor_stream

TOKEN = "fuzz-token"
#: Generated requests per operation.
EXAMPLES = 40
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def live_url(tmp_path_factory):
    session = Session(ReplaySource(lambda: corridor_stream(30.0), speed=2.0)).start()
    manager = RecordingManager(session, tmp_path_factory.mktemp("recordings"))
    with serve(create_app(session, manager, TokenGuard(TOKEN))) as url:
        yield url
    manager.close()
    session.close()


def test_no_input_gives_a_server_error(live_url):
    schema = schemathesis.openapi.from_url(f"{live_url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 11
    tried: dict[str, int] = {}
    for op in operations:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            fuzz_operation(op, mode, live_url, tried)
    print(json.dumps({"schemathesis_requests": sum(tried.values()), "by_operation": tried}))
    with_input = [k for k in tried if k.startswith(("PATCH", "POST /api/drive", "GET /api/map"))]
    assert all(tried[k] >= EXAMPLES for k in with_input), tried


def fuzz_operation(op, mode: GenerationMode, live_url: str, tried: dict[str, int]) -> None:
    """Up to EXAMPLES generated requests to ``op``, valid or invalid as ``mode`` says;
    counts them in ``tried``."""
    label = f"{op.method.upper()} {op.path}"
    tried.setdefault(label, 0)

    @given(case=op.as_strategy(generation_mode=mode))
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        suppress_health_check=list(HealthCheck),
        derandomize=True,
        database=None,
    )
    def call(case):
        tried[label] += 1
        case.call_and_validate(
            base_url=live_url,
            headers=AUTH,
            checks=[not_a_server_error, response_schema_conformance],
            timeout=10,
        )

    try:
        call()
    except Unsatisfiable:  # no parameters to make invalid: nothing to send
        assert mode is GenerationMode.NEGATIVE, label
