"""The hashed locks under requirements/ cover pyproject.toml: every requirement of the extras
each lock is for is pinned there at a version its specifier allows, with hashes, so a new or
changed dependency fails here until `make lock` is run (nothing is fetched)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
LOCKS = {
    "api.txt": ("api",),
    "api-worker.txt": ("api", "worker"),
    "api-worker-dev.txt": ("api", "worker", "dev"),
}
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")
# Linux x86_64 / CPython 3.11: what the locks are resolved for (requirements/*.txt headers).
MARKERS = {"sys_platform": "linux", "platform_system": "Linux", "python_version": "3.11"}


def pins(lock: Path) -> dict[str, tuple[Version, int]]:
    """name -> (version, number of --hash lines after it)."""
    out: dict[str, tuple[Version, int]] = {}
    current = None
    for line in lock.read_text().splitlines():
        match = PIN.match(line)
        if match:
            current = canonicalize_name(match.group(1))
            out[current] = (Version(match.group(2)), 0)
        elif current and line.strip().startswith("--hash=sha256:"):
            version, hashes = out[current]
            out[current] = (version, hashes + 1)
        elif not line.startswith(" "):
            current = None
    return out


def requirements(extras: tuple[str, ...]) -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in extras:
        lines += project["optional-dependencies"][extra]
    return [Requirement(line) for line in lines]


@pytest.mark.parametrize(("lock", "extras"), sorted(LOCKS.items()))
def test_each_lock_pins_every_requirement_of_its_extras_with_hashes(lock, extras):
    pinned = pins(ROOT / "requirements" / lock)
    stale = []
    for req in requirements(extras):
        if req.marker is not None and not req.marker.evaluate(MARKERS):
            continue
        name = canonicalize_name(req.name)
        if name not in pinned:
            stale.append(f"{req} is not in the lock")
        elif not req.specifier.contains(pinned[name][0], prereleases=True):
            stale.append(f"{req} does not allow the locked {pinned[name][0]}")
    assert not stale, f"requirements/{lock} is stale, run `make lock`: " + "; ".join(stale)
    assert all(hashes for _, hashes in pinned.values()), "every pin carries its hashes"
    assert {"setuptools", "wheel"} <= pinned.keys()  # the build backend, for --no-build-isolation


def test_the_smaller_locks_agree_with_the_full_one():
    full = pins(ROOT / "requirements" / "api-worker-dev.txt")
    for lock in ("api.txt", "api-worker.txt"):
        for name, (version, _) in pins(ROOT / "requirements" / lock).items():
            assert full[name][0] == version, f"{lock}: {name} {version} != {full[name][0]}"


def test_robosuite_is_locked_alone_for_its_no_deps_install():
    assert set(pins(ROOT / "requirements" / "robosuite.txt")) == {"robosuite"}
