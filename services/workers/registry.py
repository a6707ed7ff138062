"""The registry of stage implementations. A stage absent here is not available: a job that
needs it fails with that reason instead of pretending."""

from __future__ import annotations

import functools
import importlib
import logging
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.assets.uploaded import upload_asset_name
from services.core.costs import CostItem
from services.core.dag import stage_key
from services.core.manifest import WorkspaceManifest
from services.settings import Settings
from services.store.objects import ObjectInfo, ObjectStore

log = logging.getLogger(__name__)

# Built-in stages and the adapter module that registers each. A module is imported when a shard
# of one of its stages first runs, never before: the adapters import the stage packages (torch,
# pybullet, pycolmap), and the API process, which needs only the names (to know what is
# available), runs without them.
BUILTIN_STAGES: dict[str, str] = {
    "object": "services.workers.stages.objects",
    "ingest": "services.workers.stages.ingest",
    "reconstruct": "services.workers.stages.reconstruction",
    "align": "services.workers.stages.reconstruction",
    "decompose": "services.workers.stages.reconstruction",
    "taskspec": "services.workers.stages.taskspec",
    "tamp": "services.workers.stages.tamp",
    "augment": "services.workers.stages.augment",
    "render": "services.workers.stages.render",
    "assemble": "services.workers.stages.assemble",
    "publish": "services.workers.stages.publish",
}


# Stages that resolve the manifest's assets: before a shard of one runs, the job's uploaded
# objects (objects[].asset "upload:<name>") are registered in this process's asset library.
ASSET_STAGES = frozenset({"taskspec", "decompose", "tamp", "augment", "render", "assemble"})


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
    # Shard count of every stage of the job's DAG (e.g. how many render shards assemble merges).
    stage_shards: dict[str, int] = field(default_factory=dict)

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


class StageOverride(ValueError):
    """A module other than a built-in stage's own adapter tried to register that stage."""


def register_stage(name: str, description: str = "") -> Callable[[StageFn], StageFn]:
    """Decorator: registers `fn(ctx) -> ShardOutcome` as the implementation of stage `name`.
    A built-in stage's name is registered only by its own adapter module (BUILTIN_STAGES): an
    extra module (DREAM_EXTRA_STAGE_MODULES) adds stages, it never replaces one."""

    def wrap(fn: StageFn) -> StageFn:
        owner = BUILTIN_STAGES.get(name)
        if owner is not None and fn.__module__ != owner:
            raise StageOverride(
                f"stage {name!r} is built in ({owner}); {fn.__module__} may not override it: "
                "give the extra stage another name"
            )
        run = _with_uploaded_objects(fn) if name in ASSET_STAGES else fn
        _REGISTRY[name] = StageImpl(name, run, description or (fn.__doc__ or "").strip())
        return fn

    return wrap


def _with_uploaded_objects(fn: StageFn) -> StageFn:
    @functools.wraps(fn)
    def run(ctx: ShardContext) -> ShardOutcome:
        if any(upload_asset_name(o.asset) for o in ctx.manifest.objects):
            from services.workers.job_objects import registered_objects  # trimesh, torch

            registered_objects(ctx)
        return fn(ctx)

    return run


class StageRegistry:
    """Stage name -> implementation: the built-in stages (their adapters imported on first
    `get`) and every stage registered with `register_stage` (extra modules, tests)."""

    def names(self) -> frozenset[str]:
        return frozenset(BUILTIN_STAGES) | frozenset(_REGISTRY)

    def get(self, name: str) -> StageImpl | None:
        module = BUILTIN_STAGES.get(name)
        if name not in _REGISTRY and module is not None and module not in _loaded_modules:
            importlib.import_module(module)
            _loaded_modules.add(module)
        return _REGISTRY.get(name)

    def __getitem__(self, name: str) -> StageImpl:
        impl = self.get(name)
        if impl is None:
            raise KeyError(name)
        return impl

    def __contains__(self, name: object) -> bool:
        return name in self.names()

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self.names()))


def load_stages(extra_modules: str | tuple[str, ...] = "") -> StageRegistry:
    """The registry, with the extra stage modules (comma-separated) imported now; the
    built-in adapters wait until a shard of theirs runs."""
    if isinstance(extra_modules, str):
        extra_modules = tuple(m.strip() for m in extra_modules.split(",") if m.strip())
    for module in extra_modules:
        if module not in _loaded_modules:
            importlib.import_module(module)
            _loaded_modules.add(module)
    return StageRegistry()


def scratch_dir(prefix: str) -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix=prefix)
