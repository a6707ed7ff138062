"""The registry of stage implementations. A stage absent here is not available: a job that
needs it fails with that reason instead of pretending."""

from __future__ import annotations

import importlib
import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.core.costs import CostItem
from services.core.dag import stage_key
from services.core.manifest import WorkspaceManifest
from services.settings import Settings
from services.store.objects import ObjectInfo, ObjectStore

log = logging.getLogger(__name__)

# Built-in stage adapters; each module registers itself on import. They are imported by name,
# on first use, because they import the stage packages (torch, pybullet, pycolmap): the API
# process imports this module and must not load them.
BUILTIN_STAGE_MODULES = (
    "services.workers.stages.ingest",
    "services.workers.stages.taskspec",
    "services.workers.stages.tamp",
    "services.workers.stages.augment",
    "services.workers.stages.render",
    "services.workers.stages.assemble",
    "services.workers.stages.publish",
    "services.workers.stages.reconstruction",
)


@dataclass
class ShardContext:
    """What a stage adapter gets: ids, the manifest, the store and a scratch directory."""

    job_id: str
    tenant_id: str
    stage: str
    shard: int
    shards: int
    attempt: int
    manifest: WorkspaceManifest
    upload_key: str
    store: ObjectStore
    workdir: Path
    progress: Callable[[float, str], None] = lambda fraction, message: None
    # The runtime's Settings (embedded and distributed differ); None: get_settings().
    settings: Settings | None = None

    def key(self, *parts: str) -> str:
        return stage_key(self.job_id, self.stage, self.shard, *parts)

    def input_prefix(self, stage: str, shard: int = 0) -> str:
        return stage_key(self.job_id, stage, shard) + "/"

    def download_prefix(self, prefix: str, dest: Path) -> int:
        """Downloads every object under `prefix` to dest/<rest of its key>; returns the count."""
        n = 0
        for key in self.store.list(prefix):
            path = Path(dest) / key[len(prefix) :]
            path.parent.mkdir(parents=True, exist_ok=True)
            self.store.get_file(key, path)
            n += 1
        return n

    def upload_dir(self, local_dir: Path, *prefix: str) -> list[ObjectInfo]:
        """Uploads every file under local_dir to this shard's keys (sorted, deterministic)."""
        out = []
        for path in sorted(p for p in Path(local_dir).rglob("*") if p.is_file()):
            rel = path.relative_to(local_dir).as_posix()
            out.append(self.store.put_file(self.key(*prefix, rel), path))
        return out


@dataclass
class ShardOutcome:
    artifacts: list[ObjectInfo] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    costs: list[CostItem] = field(default_factory=list)


@dataclass(frozen=True)
class StageImpl:
    name: str
    run: Callable[[ShardContext], ShardOutcome]
    description: str = ""


_REGISTRY: dict[str, StageImpl] = {}
_loaded_modules: set[str] = set()


StageFn = Callable[[ShardContext], ShardOutcome]


def register_stage(name: str, description: str = "") -> Callable[[StageFn], StageFn]:
    """Decorator: registers `fn(ctx) -> ShardOutcome` as the implementation of stage `name`."""

    def wrap(fn: StageFn) -> StageFn:
        _REGISTRY[name] = StageImpl(name, fn, description or (fn.__doc__ or "").strip())
        return fn

    return wrap


def load_stages(extra_modules: str | tuple[str, ...] = "") -> dict[str, StageImpl]:
    """Imports built-in and extra stage modules (comma-separated) and returns the registry."""
    if isinstance(extra_modules, str):
        extra_modules = tuple(m.strip() for m in extra_modules.split(",") if m.strip())
    for module in (*BUILTIN_STAGE_MODULES, *extra_modules):
        if module not in _loaded_modules:
            importlib.import_module(module)
            _loaded_modules.add(module)
    return _REGISTRY


def scratch_dir(prefix: str) -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix=prefix)
