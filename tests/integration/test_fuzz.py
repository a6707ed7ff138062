"""Schemathesis against a real API server (real Postgres, Redis and MinIO): cases generated from
/openapi.json, valid and schema-violating, for every operation, sent with a valid key; no
response may be a 5xx while the dependencies are up."""

from __future__ import annotations

import io
import json
from collections import Counter

import httpx
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from PIL import Image
from schemathesis import GenerationMode
from sqlalchemy import select

from services.store.models import Upload
from tests.integration.test_tenant_isolation import cancel_jobs, make_tenant_objects

# Operations whose inputs have few distinct values (no parameters) yield fewer cases than this;
# the rest make up the total, which the test checks (>= MIN_CASES).
EXAMPLES_PER_OPERATION = 40
MIN_CASES = 1000


@schemathesis.serializer("application/x-ndjson")
def _ndjson(ctx, value) -> dict:
    """/v1/batches' JSON Lines body: a generated string as it is, anything else as one line of
    JSON (the negative cases)."""
    if isinstance(value, bytes):
        return {"data": value}
    text = value if isinstance(value, str) else json.dumps(value)
    return {"data": text.encode("utf-8", "surrogatepass")}


@pytest.fixture(scope="module")
def fuzz_schema(api):
    return schemathesis.openapi.from_url(f"{api.url}/openapi.json")


def _operations(schema) -> list:
    operations = []
    for result in schema.get_all_operations():
        operations.append(result.ok())  # an operation the loader cannot read fails here
    return operations


# Path parameter -> the TenantObjects field holding the fuzzing tenant's own object of that kind.
OWN_OBJECT = {
    "job_id": "job_id",
    "upload_id": "upload_id",
    "batch_id": "batch_id",
    "endpoint_id": "webhook_id",
    "run_id": "finetune_id",
    "schedule_id": "schedule_id",
    "evaluation_id": "evaluation_id",
}


def test_no_generated_request_gets_a_5xx(api, fuzz_schema, make_tenant, runtime, small_video):
    tenant = make_tenant("fuzz")
    own = make_tenant_objects(api.url, runtime, tenant, small_video)
    operations = _operations(fuzz_schema)
    published = {(op.method.upper(), op.path) for op in operations}
    served = set(httpx.get(f"{api.url}/openapi.json", timeout=30).json()["paths"])
    assert {path for _, path in published} == served

    cases: Counter[str] = Counter()
    statuses: Counter[str] = Counter()
    server_errors: list[str] = []
    session = requests.Session()

    def send(label: str, case) -> None:
        response = case.call(base_url=api.url, session=session, headers=tenant.headers, timeout=60)
        cases[label] += 1
        statuses[f"{label} {response.status_code}"] += 1
        if response.status_code >= 500:
            server_errors.append(
                f"{label} -> {response.status_code} {response.content[:300]!r} "
                f"(query={case.query!r}, body={_short(case.body)})"
            )

    try:
        for operation in operations:
            _fuzz_operation(operation, send)  # ids generated: mostly 404s
            names = [p.name for p in operation.path_parameters]
            if names:  # the tenant's own objects: the code past the lookup
                unknown = sorted(set(names) - set(OWN_OBJECT))
                assert not unknown, f"{operation.path}: no object to fuzz {unknown} with"
                ids = {n: getattr(own, OWN_OBJECT[n]) for n in names}
                _fuzz_operation(operation, send, path_parameters=ids)
    finally:
        cancel_jobs(runtime, own.job_id)

    session.close()
    total = sum(cases.values())
    assert not server_errors, "\n".join(server_errors[:20])
    assert set(cases) == {f"{m} {p}" for m, p in published}, "an operation got no case"
    assert total >= MIN_CASES, dict(cases)
    # The key was good: most operations answered something other than 401 to some case.
    authorised = {k.rsplit(" ", 1)[0] for k in statuses if not k.endswith(" 401")}
    assert len(authorised) == len(cases), sorted(set(cases) - authorised)
    print(f"{total} cases over {len(cases)} operations:", dict(sorted(statuses.items())))


def _fuzz_operation(operation, send, path_parameters: dict | None = None) -> None:
    """Sends up to EXAMPLES_PER_OPERATION cases of one operation, valid and schema-violating;
    with path_parameters, those parameters are fixed (the rest is generated)."""
    label = f"{operation.method.upper()} {operation.path}"
    strategy = operation.as_strategy(
        GenerationMode.POSITIVE, path_parameters=path_parameters
    ) | operation.as_strategy(GenerationMode.NEGATIVE, path_parameters=path_parameters)

    @settings(
        max_examples=EXAMPLES_PER_OPERATION,
        deadline=None,
        derandomize=True,  # the same cases on every run
        database=None,
        phases=(Phase.explicit, Phase.generate),
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def run(case) -> None:
        send(label, case)

    run()


def _short(body) -> str:
    text = repr(body)
    return text if len(text) < 200 else text[:200] + "..."


def test_an_upload_whose_row_the_database_refuses_leaves_no_object(api, make_tenant, runtime):
    # Postgres refuses a NUL in a text column (DataError -> 422) after the bytes were put into
    # the store; the object used to stay there, named by no row.
    tenant = make_tenant("nul")
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), (1, 2, 3)).save(buf, format="PNG")
    response = httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": "still\x00.png"},
        content=buf.getvalue(),
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert response.status_code == 422, response.text
    assert runtime.store.list(f"uploads/{tenant.tenant_id}/") == []
    with runtime.session() as s:
        assert s.scalars(select(Upload).where(Upload.tenant_id == tenant.tenant_id)).all() == []
    # The same bytes under a storable name are an ordinary upload, stored once.
    again = httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": "still.png"},
        content=buf.getvalue(),
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert again.status_code == 201, again.text
    assert len(runtime.store.list(f"uploads/{tenant.tenant_id}/")) == 1
