"""Hostile manifests against the real API, Postgres, Redis and MinIO (issue 18, items 5 and 6):
NaN / Infinity numbers and file-path assets are answered 422 with the JSON path, nothing is
stored, and a file name longer than its column is kept cut, not answered 503."""

from __future__ import annotations

import json

import httpx
import pytest
from sqlalchemy import func, select

from services.store.models import Job
from tests.factories.manifest import make_manifest


def _post(api, tenant, video_path, manifest_text: str, filename: str | None = None):
    with open(video_path, "rb") as fh:
        return httpx.post(
            f"{api.url}/v1/jobs",
            headers=tenant.headers,
            files={
                "video": (filename or video_path.name, fh, "video/mp4"),
                "manifest": ("manifest.json", manifest_text, "application/json"),
            },
            timeout=60,
        )


def _nan_quaternion() -> dict:
    data = make_manifest(until="ingest")
    data["cameras"]["fixed"]["extrinsics"]["orientation_wxyz"] = [float("nan"), 0.0, 0.0, 0.0]
    return data


def _infinite_calibration() -> dict:
    data = make_manifest(until="ingest")
    data["human_time"]["calibration_s"] = float("inf")
    return data


def _path_asset() -> dict:
    data = make_manifest(until="ingest")
    data["objects"][1]["asset"] = "/etc/ssl/certs/../../../root/secret.obj"
    return data


HOSTILE = [
    ("nan-quaternion", _nan_quaternion, "cameras.fixed.extrinsics.orientation_wxyz.0",
     "finite number"),
    ("infinite-calibration", _infinite_calibration, "human_time.calibration_s", "finite number"),
    ("path-asset", _path_asset, "objects.1.asset", "file path"),
]  # fmt: skip


def _stored(runtime, tenant) -> tuple[int, list[str]]:
    with runtime.session() as s:
        jobs = s.scalar(
            select(func.count()).select_from(Job).where(Job.tenant_id == tenant.tenant_id)
        )
    return jobs, runtime.store.list(f"uploads/{tenant.tenant_id}/")


@pytest.mark.parametrize(("make", "path", "reason"), [c[1:] for c in HOSTILE],
                         ids=[c[0] for c in HOSTILE])  # fmt: skip
def test_hostile_manifest_is_422_with_its_path_and_nothing_is_stored(
    api, make_tenant, runtime, small_video, make, path, reason
):
    tenant = make_tenant()
    text = json.dumps(make())  # NaN / Infinity tokens, as a hostile client writes them
    resp = _post(api, tenant, small_video, text)
    assert resp.status_code == 422, resp.text
    errors = resp.json()["errors"]
    assert [e["path"] for e in errors] == [path], errors
    assert reason in errors[0]["message"]
    if path.endswith(".asset"):  # the answer names what may be used instead
        assert "block" in errors[0]["message"] and "red_bowl" in errors[0]["message"]
    assert "Retry-After" not in resp.headers
    assert _stored(runtime, tenant) == (0, [])


def test_a_batch_line_with_a_path_asset_is_refused_with_its_path(
    api, make_tenant, runtime, small_video
):
    tenant = make_tenant()
    upload = httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": "capture.mp4"},
        content=small_video.read_bytes(),
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert upload.status_code == 201, upload.text
    line = {"upload": upload.json()["upload_id"], "manifest": _path_asset()}
    resp = httpx.post(
        f"{api.url}/v1/batches",
        content=json.dumps(line).encode(),
        headers={**tenant.headers, "Content-Type": "application/x-ndjson"},
        timeout=60,
    )
    assert resp.status_code == 201, resp.text  # a batch is answered line by line
    [result] = resp.json()["results"]
    assert result["status"] == 422 and result["job"] is None, result
    assert "manifest.objects.1.asset" in {e["path"] for e in result["errors"]}, result
    assert _stored(runtime, tenant)[0] == 0


def test_an_overlong_file_name_is_cut_to_its_column_not_503(api, make_tenant, runtime, small_video):
    tenant = make_tenant()
    name = "v" * 600 + ".mp4"
    resp = _post(api, tenant, small_video, json.dumps(make_manifest(until="ingest")), name)
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]
    try:
        with runtime.session() as s:
            stored = s.get(Job, job_id).upload_filename
        assert stored == name[:256]
    finally:
        httpx.post(f"{api.url}/v1/jobs/{job_id}/cancel", headers=tenant.headers)


def test_a_value_postgres_cannot_store_is_422_not_503(api, make_tenant, small_video):
    tenant = make_tenant()
    resp = httpx.post(
        f"{api.url}/v1/uploads",
        params={"filename": "capture\x00.mp4"},  # Postgres text refuses NUL: a DataError
        content=small_video.read_bytes(),
        headers={**tenant.headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )
    assert resp.status_code == 422, resp.text
    assert "Retry-After" not in resp.headers
    assert "cannot be stored" in resp.json()["detail"]
