"""Integration fixtures: the real Postgres, Redis and MinIO that `make test` started (their
URLs arrive as DREAM_* variables), an API server process and worker processes per test."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from services.settings import Settings
from services.store import repo
from services.store.db import session_scope
from services.workers.runner import Runtime, build_runtime

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
REQUIRED = ("DREAM_DATABASE_URL", "DREAM_BROKER_URL", "DREAM_S3_ENDPOINT")

# Fast failure detection for tests: short leases, a quick reconciler, few deliveries.
TEST_ENV = {
    "DREAM_LEASE_S": "3",
    "DREAM_RECONCILE_INTERVAL_S": "1",
    "DREAM_MAX_DELIVERIES": "3",
    "DREAM_REQUEUE_STALE_QUEUED_S": "30",
    "DREAM_EXTRA_STAGE_MODULES": "debug_stages",
    "DREAM_ENV": "test",
}


@pytest.fixture(scope="session")
def _require_services():
    missing = [v for v in REQUIRED if not os.environ.get(v)]
    if missing:
        pytest.fail(
            f"integration tests need real servers ({', '.join(missing)} unset): "
            "run them through `make test`",
            pytrace=False,
        )


def child_env(**overrides: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(TEST_ENV)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(ROOT), env.get("PYTHONPATH", "")])
    env.update(overrides)
    return env


@pytest.fixture(scope="session")
def settings(_require_services) -> Settings:
    os.environ.update(TEST_ENV)
    sys.path.insert(0, str(HERE))
    return Settings()


@pytest.fixture(scope="session")
def runtime(settings) -> Runtime:
    rt = build_runtime(settings)
    rt.store.ensure_ready()
    return rt


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class ApiServer:
    url: str
    process: subprocess.Popen
    log: Path


def start_api(tmp_path: Path, **env: str) -> ApiServer:
    port = free_port()
    log = tmp_path / f"api-{port}.log"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "serve", "--port", str(port)],
        env=child_env(**env),
        stdout=log.open("wb"),
        stderr=subprocess.STDOUT,
        cwd=ROOT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"API exited: {log.read_text()[-3000:]}")
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                return ApiServer(url, proc, log)
        except httpx.HTTPError:
            time.sleep(0.2)
    raise RuntimeError(f"API did not start: {log.read_text()[-3000:]}")


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


@pytest.fixture(scope="session")
def api(settings, tmp_path_factory) -> Iterator[ApiServer]:
    server = start_api(tmp_path_factory.mktemp("api"))
    yield server
    stop_process(server.process)


@dataclass
class Workers:
    tmp: Path
    started: list[subprocess.Popen] = field(default_factory=list)

    def start(
        self, queues: str, name: str, *, pool: str = "prefork", **env: str
    ) -> subprocess.Popen:
        log = self.tmp / f"worker-{name}.log"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.cli",
                "worker",
                "--queues",
                queues,
                "--pool",
                pool,
                "--concurrency",
                "1",
                "--name",
                f"{name}@%h",
                "--log-level",
                "info",
            ],
            env=child_env(**env),
            stdout=log.open("wb"),
            stderr=subprocess.STDOUT,
            cwd=ROOT,
            start_new_session=True,
        )
        self.started.append(proc)
        return proc

    def log_of(self, name: str) -> str:
        path = self.tmp / f"worker-{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""


@pytest.fixture
def workers(settings, tmp_path) -> Iterator[Workers]:
    pool = Workers(tmp_path)
    yield pool
    for proc in pool.started:
        stop_process(proc)


@dataclass
class TenantKey:
    tenant_id: str
    name: str
    key: str

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.key}"}


@pytest.fixture
def make_tenant(settings):
    counter = iter(range(10_000))

    def factory(prefix: str = "t") -> TenantKey:
        name = f"{prefix}-{os.getpid()}-{time.time_ns()}-{next(counter)}"
        with session_scope(settings.database_url) as s:
            tenant = repo.create_tenant(s, name=name)
            _, key = repo.create_api_key(s, tenant_id=tenant.id, label="test")
            return TenantKey(tenant.id, name, key)

    return factory


def wait_for(predicate, *, timeout: float, interval: float = 0.25, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")
