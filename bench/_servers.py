"""Processes the benchmarks start against the real servers: the API (`dream serve`) and Celery
workers (`dream worker`), each in its own process group so that stopping one stops its pool."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
# The test-only stages (debug_fanout, debug_collect) live beside the integration tests.
DEBUG_STAGES_DIR = ROOT / "tests" / "integration"
REQUIRED_ENV = ("DREAM_DATABASE_URL", "DREAM_BROKER_URL", "DREAM_S3_ENDPOINT")


def missing_env() -> list[str]:
    return [name for name in REQUIRED_ENV if not os.environ.get(name)]


def run_server_bench(
    name: str,
    config,
    run: Callable[[object], dict],
    print_table: Callable[[dict], None],
) -> int:
    """The main of a benchmark against real servers: refuse without them (exit 2), run, write
    config.out as JSON, print the table. SIGTERM unwinds like Ctrl-C, so the finally blocks
    stop every process the bench started."""
    missing = missing_env()
    if missing:
        print(f"{name} bench needs real servers ({', '.join(missing)} unset): run it through "
              "`make bench` or deploy/scripts/run-with-services.sh", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    results = run(config)
    config.out.parent.mkdir(parents=True, exist_ok=True)
    config.out.write_text(json.dumps(results, indent=2) + "\n")
    print_table(results)
    print(f"wrote {config.out}")
    return 0


def child_env(**overrides: str) -> dict[str, str]:
    """This process's environment (the DREAM_* server URLs included) plus the debug stages."""
    env = dict(os.environ)
    env["DREAM_EXTRA_STAGE_MODULES"] = "debug_stages"
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(DEBUG_STAGES_DIR), str(ROOT), env.get("PYTHONPATH", "")) if p)
    env.update(overrides)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_process(proc: subprocess.Popen, *, grace_s: float = 20.0) -> None:
    """SIGTERM to the process group (a Celery worker's pool children included), then SIGKILL."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            return
        proc.wait(timeout=10)


@dataclass
class Started:
    name: str
    process: subprocess.Popen
    log: Path

    def tail(self, chars: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-chars:] if self.log.exists() else ""


class ProcessGroup:
    """Every process a benchmark starts; `stop_all()` (in a finally) stops what is left."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = Path(log_dir)
        self.started: list[Started] = []

    def _spawn(self, name: str, argv: list[str], env: dict[str, str]) -> Started:
        log = self.log_dir / f"{name}.log"
        with log.open("wb") as out:
            proc = subprocess.Popen(argv, env=env, stdout=out, stderr=subprocess.STDOUT,
                                    cwd=ROOT, start_new_session=True)
        started = Started(name, proc, log)
        self.started.append(started)
        return started

    def start_api(self, name: str = "api", **env: str) -> tuple[Started, str]:
        """Starts `dream serve` on a free loopback port; returns it and its base URL once
        /healthz answers."""
        port = free_port()
        started = self._spawn(name, [sys.executable, "-m", "services.cli", "serve",
                                     "--port", str(port), "--log-level", "warning"],
                              child_env(**env))
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if started.process.poll() is not None:
                raise RuntimeError(f"API exited: {started.tail()}")
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    return started, url
            except httpx.HTTPError:
                time.sleep(0.2)
        raise RuntimeError(f"API did not start: {started.tail()}")

    def start_worker(self, name: str, queues: str, **env: str) -> Started:
        """Starts one `dream worker` (prefork pool of one child) as node `name@host`."""
        return self._spawn(name, [sys.executable, "-m", "services.cli", "worker",
                                  "--queues", queues, "--pool", "prefork", "--concurrency", "1",
                                  "--name", f"{name}@%h", "--log-level", "warning"],
                           child_env(**env))

    def stop(self, started: Started) -> None:
        stop_process(started.process)
        if started in self.started:
            self.started.remove(started)

    def stop_all(self) -> None:
        for started in reversed(self.started):
            stop_process(started.process)
        self.started.clear()
