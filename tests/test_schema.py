"""A bounded property-based run (schemathesis) of every endpoint of a real server: no 5xx,
and every answer matches the OpenAPI schema (status codes, content types, bodies).

Left out: schemathesis' positive-data check, which expects any schema-valid request to be
accepted; ours are refused on what no schema says (random bytes are no JPEG: 415)."""
import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis.checks import (content_type_conformance, not_a_server_error, response_headers_conformance,  # noqa: E402
                                 response_schema_conformance, status_code_conformance)

from test_service import start_server  # noqa: E402


def test_every_endpoint_keeps_its_schema(lite_bundle):
    proc, url = start_server(lite_bundle[0], max_upload_mb=2)
    try:
        schema = schemathesis.openapi.from_url(url + "/openapi.json")
        ran = []
        for result in schema.get_all_operations():
            op = result.ok()

            @given(case=op.as_strategy())
            @settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                      database=None)
            def check(case):
                case.call_and_validate(checks=[not_a_server_error, status_code_conformance, content_type_conformance,
                                               response_schema_conformance, response_headers_conformance])

            check()
            ran.append(op.label)
        assert {"POST /v1/reconstruct", "GET /v1/objects", "GET /readyz", "GET /metrics"} <= set(ran), ran
    finally:
        proc.terminate()
        proc.wait(10)
