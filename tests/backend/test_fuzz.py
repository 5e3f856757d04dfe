"""Generated bad input for every route, from the service's own OpenAPI schema (Schemathesis):
whatever arrives, with whichever role's token, the answer is never a 500."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from tests.service_helpers import seed_experiment

ROLES = ("agent", "annotator", "teacher", "researcher")


@pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)
def test_no_input_makes_the_service_fail(api):
    seed_experiment(api.agent_client(), pairs=2)  # so that some ids in generated paths exist
    schema = schemathesis.openapi.from_asgi("/openapi.json", api.client.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) > 20
    failures = []
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=20,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def call(case):  # an unhandled exception in a route also fails it: the in-process
            for role in ROLES:  # client raises it (with the generated case) instead of a 500
                response = case.call(headers=api.as_(role))
                if response.status_code >= 500:
                    failures.append((role, case.method, case.formatted_path, response.text))

        call()
    assert failures == []
