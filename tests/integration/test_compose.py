"""The compose file stays valid (Debian's docker-compose validates it offline), the k8s manifests
parse, both create the read-only presign account, and the images install from the hashed locks."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_docker_compose_config_is_valid():
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.fail("docker-compose is missing: deploy/scripts/install-deps.sh installs it")
    result = subprocess.run(
        [
            exe,
            "-f",
            str(ROOT / "docker-compose.yml"),
            "--env-file",
            str(ROOT / "deploy" / ".env.example"),
            "config",
            "-q",
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr


def test_k8s_manifests_parse_and_create_the_presign_account():
    import yaml

    kinds = {}
    for path in sorted((ROOT / "deploy" / "k8s").glob("*.yaml")):
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                assert {"apiVersion", "kind", "metadata"} <= doc.keys(), path
                kinds[doc["metadata"]["name"]] = doc["kind"]
    assert kinds["dream-minio-init"] == "Job" and kinds["dream-migrate"] == "Job"
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    [init] = [
        doc
        for doc in yaml.safe_load_all((ROOT / "deploy" / "k8s" / "minio-init.yaml").read_text())
        if doc
    ]
    [container] = init["spec"]["template"]["spec"]["containers"]
    k8s_script = container["args"][0]
    compose_script = compose["services"]["minio-init"]["command"][0]
    for script in (k8s_script, compose_script):
        # Read-only: the one policy grants GetObject and nothing else.
        assert '"Action":["s3:GetObject"]' in script and "s3:PutObject" not in script
        assert "mc admin user add" in script
        assert "mc admin policy attach dream dream-presign" in script
    # The same MinIO release everywhere, never :latest.
    [tag] = set(re.findall(r"RELEASE\.[0-9T-]+Z", compose["services"]["minio"]["image"]))
    assert compose["services"]["minio-init"]["image"] == compose["services"]["minio"]["image"]
    assert container["image"] == f"minio/minio:{tag}"
    assert f"MINIO_IMAGE_TAG={tag}" in (ROOT / "deploy" / ".env.example").read_text()


def test_images_install_from_the_hashed_locks():
    for name, lock in [
        ("Dockerfile.api", "requirements/api.txt"),
        ("Dockerfile.worker", "requirements/api-worker.txt"),
        ("Dockerfile.worker-gpu", "requirements/api-worker.txt"),
    ]:
        text = (ROOT / "deploy" / "docker" / name).read_text()
        assert f"--require-hashes -r {lock}" in text, name
        assert "--no-deps --no-build-isolation ." in text, name
        pins = [line for line in (ROOT / lock).read_text().splitlines() if "==" in line]
        assert pins and all(" \\" in line for line in pins if not line.startswith("#")), lock
