"""Schemathesis over the whole API of a real ``brass serve --workers 1`` (uvicorn on
127.0.0.1, a SQLite file in tmp_path, one render worker process).

The schema is the server's own ``/openapi.json``. Every operation gets positive
(schema-valid) and negative (schema-violating) cases, derandomized so a run is
repeatable; every built-in check runs on every answer (no 5xx, status codes, content
types, headers and bodies as documented, invalid data rejected, valid data accepted,
Allow on 405, auth not ignored, ...). It runs once on a server without a token and
once on a server with one (the cases then carry it). All failures are collected, each
with a curl command that reproduces it, and reported together.
"""

from __future__ import annotations

import re
import time
from collections import Counter

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import CHECKS, load_all_checks
from schemathesis.config import SchemathesisConfig
from schemathesis.core.failures import Failure, FailureGroup

from tests.kernels.schema_check import SCHEMA_SILENT_RULES

# Cases per operation and generation mode; with about twenty operations and both modes
# that is over the 1000 cases the suite promises per server (asserted below), in under
# a minute a server on the 2-core machine (the suite has 15 minutes in all).
CASES_PER_MODE = 36
MIN_CASES = 1000
# The server's limits are small so that the valid scenes the fuzzer sends render fast
# on the shared cores; the queue is large so that fuzzing never fills it.
FUZZ_ENV = {
    "BRASS_MAX_PIXEL_SAMPLES": str(64 * 64 * 4),
    "BRASS_MAX_PRIMITIVES": "200",
    "BRASS_MAX_BODY_BYTES": str(256 * 1024),
    "BRASS_MAX_QUEUE": "100000",
    # An event stream ends only when its lifetime does: short, so each case is answered.
    "BRASS_SSE_MAX_STREAM_SECONDS": "0.2",
}
# A schema-valid scene may still be refused with a 422 that names the field, for a rule
# no JSON Schema states (SCHEMA_SILENT_RULES: look_at differs from position, a triangle
# has an area, a transform is invertible, an index points at a vertex, the size limits
# above, ...). positive_data_acceptance lets a 422 through on POST /v1/jobs only, and the
# test then checks each of its errors is one of those rules (anything else is the schema
# and the parser disagreeing); the 422 is still checked as the documented problem+json.
# The filter below matches every POST and every operation on /v1/jobs (404: a retry of
# an unknown job).
CONFIG = """
[[operations]]
include-method = "POST"
include-path = "/v1/jobs"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "404", "409", "413", "422", "429"]
"""
METHODS = {"GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS"}


def _all_checks() -> list:
    load_all_checks()
    return list(CHECKS.get_all())


def _curl(case, headers: dict[str, str]) -> str:
    """The case as a curl command (cut: a generated scene can be large)."""
    curl = case.as_curl_command(headers)
    return curl if len(curl) < 1500 else f"{curl[:1500]} ...({len(curl)} characters)"


def _fuzz(schema, base_url: str, headers: dict[str, str]) -> tuple[Counter, dict[str, str]]:
    """Run every operation in both modes: (cases per operation and answers to valid
    submissions, {operation: failure -> a curl command that reproduces it})."""
    checks = _all_checks()
    counts: Counter = Counter()
    failures: dict[str, str] = {}
    for result in schema.get_all_operations():
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            _fuzz_operation(result.ok(), mode, base_url, headers, checks, counts, failures)
    return counts, failures


def _fuzz_operation(operation, mode, base_url, headers, checks, counts, failures) -> None:
    @settings(
        max_examples=CASES_PER_MODE,
        derandomize=True,
        database=None,
        deadline=None,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=operation.as_strategy(generation_mode=mode))
    def run(case):
        counts[operation.label] += 1
        try:
            response = case.call(base_url=base_url, headers=headers)
            if mode is GenerationMode.POSITIVE and operation.label == "POST /v1/jobs":
                counts[f"valid submission answered {response.status_code}"] += 1
                for error in response.json().get("errors", []) if response.status_code == 422 else []:  # fmt: skip
                    if not SCHEMA_SILENT_RULES.search(error["message"]):
                        where = re.sub(r"\[\d+\]", "[i]", error["path"])
                        if where.startswith("materials."):  # names are free text, dots too
                            where = "materials.*"
                        what = error["message"].partition(", got")[0][:80]
                        key = f"{operation.label}: schema-valid scene refused: {where}: {what}"
                        failures.setdefault(key, f"{_curl(case, headers)}\n    at {error['path']}")
            case.validate_response(response, checks=checks, headers=headers)
        except (Failure, FailureGroup) as exc:  # keep one reproduction of each kind
            for failure in getattr(exc, "exceptions", [exc]):
                key = f"{operation.label}: {failure.title}"
                failures.setdefault(key, f"{_curl(case, headers)}\n    {failure.message[:400]}")

    try:
        run()
    except Unsatisfiable:
        # Nothing to break: an operation without parameters or body has no invalid input.
        if mode is not GenerationMode.NEGATIVE or operation.definition.raw.get("parameters"):
            raise
        counts[f"valid only: {operation.label}"] += 1


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("token", [None, "fuzz-t0ken"], ids=["no-token", "token"])
def test_schemathesis_every_operation_all_checks(start_server, token):
    server = start_server(workers=1, env=FUZZ_ENV, token=token)
    config = SchemathesisConfig.from_str(CONFIG)
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json", config=config)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    t0 = time.monotonic()
    counts, failures = _fuzz(schema, server.url, headers)
    seconds = time.monotonic() - t0
    total = sum(n for label, n in counts.items() if label.split()[0] in METHODS)
    print(f"\nschemathesis ({'token' if token else 'no token'}): {total} cases in {seconds:.0f} s")
    for label, n in sorted(counts.items()):
        print(f"  {n:5d}  {label}")
    report = "\n".join(f"{key}\n    {curl}" for key, curl in sorted(failures.items()))
    assert not failures, f"{len(failures)} kinds of failure:\n{report}"
    assert total >= MIN_CASES, counts
    expected = {"GET /v1/jobs", "POST /v1/jobs", "GET /v1/jobs/{job_id}", "GET /v1/workers"}
    assert expected <= set(counts), sorted(counts)
    assert server.proc.poll() is None, server.output()[-3000:]
