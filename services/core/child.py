"""A bounded child process that answers one JSON request with one JSON line: how untrusted
files (uploaded videos, uploaded meshes) are opened, so a hostile one costs one process capped
in wall time and address space, never the caller."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

_PROJECT_ROOT = Path(__file__).resolve().parents[2]


class ChildTimedOut(Exception):
    """The child did not answer within its wall-time limit (it was killed)."""


class ChildGaveNoAnswer(Exception):
    """The child exited without a JSON line (killed by its memory cap, or it crashed)."""

    def __init__(self, returncode: int, stderr_tail: str) -> None:
        super().__init__(f"exited with status {returncode} {stderr_tail}".strip())
        self.returncode, self.stderr_tail = returncode, stderr_tail


def run_json_child(entry: str, request: dict[str, Any], *, timeout_s: float) -> dict[str, Any]:
    """Runs `python -c entry` with this project importable (cwd: the temp directory), sends
    `request` as JSON on stdin and returns the last line of its stdout parsed as JSON."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_PROJECT_ROOT), env.get("PYTHONPATH")) if p)
    try:
        done = subprocess.run(
            [sys.executable, "-c", entry],
            input=json.dumps(request).encode(),
            capture_output=True,
            timeout=timeout_s,
            env=env,
            check=False,
            cwd=tempfile.gettempdir(),
        )
    except subprocess.TimeoutExpired:
        raise ChildTimedOut from None
    try:
        return json.loads(done.stdout.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        tail = " ".join(done.stderr.decode(errors="replace").strip().splitlines()[-1:])
        raise ChildGaveNoAnswer(done.returncode, tail) from None


def read_request(memory_bytes_key: str | None = None) -> dict[str, Any]:
    """The child side: the request from stdin; with `memory_bytes_key`, the address space is
    capped at request[memory_bytes_key] bytes first (when it is set)."""
    request = json.loads(sys.stdin.read())
    cap = request.get(memory_bytes_key) if memory_bytes_key else None
    if cap:
        cap_address_space(int(cap))
    return request


def cap_address_space(cap: int) -> None:
    resource.setrlimit(resource.RLIMIT_AS, (cap, cap))


def answer(reply: dict[str, Any]) -> None:
    """The child side: the one JSON line the parent reads."""
    sys.stdout.write(json.dumps(reply) + "\n")
    sys.stdout.flush()
