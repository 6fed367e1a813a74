"""Schemathesis fuzzing of the OpenAPI schema against the real app: no input may produce a 5xx.

Bounded and derandomised (a fixed number of examples per operation, the same ones every run) so
it stays fast and reproducible. 503 is allowed only as the documented overload/not-ready answer
(with Retry-After). Driven through Hypothesis directly: schemathesis' pytest plugin
(``from_fixture``) does not run under the pytest installed here.
"""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings
from service_testkit import settings_for_tests

from service.app import create_app

MAX_EXAMPLES = 30
FUZZ_SETTINGS = settings(
    max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck)
)


def check_response(case) -> None:
    response = case.call()
    headers = {name.lower(): values[0] for name, values in response.headers.items()}  # name -> [values]
    label = f"{case.method} {case.formatted_path}"
    if response.status_code == 503:
        assert headers.get("retry-after"), f"{label}: 503 without Retry-After: {response.text[:300]}"
        return
    assert response.status_code < 500, f"{label}: {response.status_code} {response.text[:500]}"
    is_json = headers.get("content-type", "").startswith("application/json")
    if response.status_code >= 400 and is_json:
        assert "error" in response.json(), f"{label}: not the error format: {response.text[:300]}"


def test_no_generated_request_gets_a_5xx(model):
    from schemathesis.python.asgi import shutdown_lifespans

    app = create_app(settings_for_tests(warmup=False), model=model)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert any(op.path == "/plan" for op in operations)
    try:
        for operation in operations:

            @given(case=operation.as_strategy())
            @FUZZ_SETTINGS
            def fuzz(case) -> None:
                check_response(case)

            fuzz()
    finally:
        shutdown_lifespans()  # schemathesis started the app's lifespan once; stop it with the test
