"""The import contract: import-linter's contracts in pyproject.toml (layers, independent stages,
framework-free stages and core) and no import cycle between modules (grimp), checked on the tree
and, to show each rule can fail, on a small seeded package written to tmp_path."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[2]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
STAGES = ("reconstruction", "planner", "renderer", "dataset", "training")


# --- the checkers -------------------------------------------------------------------------


def lint_imports(config: Path, *, pythonpath: Path | None = None) -> tuple[bool, str]:
    """Run import-linter on `config` without its cache; (every contract kept, its report)."""
    env = {**os.environ, "COLUMNS": "250", "NO_COLOR": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(pythonpath), env.get("PYTHONPATH"))
                                            if p)
    done = subprocess.run([str(LINT_IMPORTS), str(config), "--no-cache"],
                          cwd=config.parent, env=env, capture_output=True, text=True, timeout=240)
    return done.returncode == 0, done.stdout + done.stderr


def broken_contracts(report: str) -> set[str]:
    """Names of the contracts the report lists as BROKEN."""
    return {m.group(1) for m in re.finditer(r"^(.+?) BROKEN( \(.*\))?$", report, re.MULTILINE)}


def find_import_cycles(graph: grimp.ImportGraph, package: str) -> list[list[str]]:
    """Every strongly connected component of more than one module among `package`'s modules
    (Tarjan, iterative), each as a shortest cycle through its first module in sorted order;
    breaking that cycle in a larger component shows the next one."""
    modules = sorted(m for m in graph.modules if m == package or m.startswith(package + "."))
    inside = set(modules)
    edges = {m: sorted(graph.find_modules_directly_imported_by(m) & inside) for m in modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    for start in modules:
        if start in index:
            continue
        work = [(start, iter(edges[start]))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        components.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(edges[child])))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return [_shortest_cycle(component, edges) for component in sorted(components)]


def _shortest_cycle(component: list[str], edges: dict[str, list[str]]) -> list[str]:
    """A shortest cycle through the component's first module (breadth first within it)."""
    first, members = component[0], set(component)
    parent: dict[str, str] = {}
    frontier = [first]
    while frontier:
        following = []
        for node in frontier:
            for child in edges[node]:
                if child == first:
                    path = [node]
                    while path[-1] != first:
                        path.append(parent[path[-1]])
                    return path[::-1]
                if child in members and child not in parent:
                    parent[child] = node
                    following.append(child)
        frontier = following
    raise AssertionError(f"{component} is not strongly connected")


def describe_cycle(graph: grimp.ImportGraph, cycle: list[str], source_root: Path) -> str:
    """`a -> b (a.py:12) -> a (b.py:3)`: each import of the cycle with the file and lines it is
    written at, relative to source_root (the folder holding the top-level package)."""
    steps = [cycle[0]]
    for importer, imported in zip(cycle, cycle[1:] + cycle[:1], strict=True):
        lines = sorted(d["line_number"] for d in graph.get_import_details(
            importer=importer, imported=imported))
        module = Path(*importer.split("."))
        path = module.with_suffix(".py")
        if not (source_root / path).exists():
            path = module / "__init__.py"
        steps.append(f"{imported} ({path}:{','.join(map(str, lines))})")
    return " -> ".join(steps)


# --- the tree -----------------------------------------------------------------------------


def test_the_tree_keeps_the_import_linter_contracts():
    kept, report = lint_imports(ROOT / "pyproject.toml")
    assert kept, report


def test_the_tree_has_no_import_cycles():
    graph = grimp.build_graph("services", cache_dir=None)
    cycles = [describe_cycle(graph, c, ROOT) for c in find_import_cycles(graph, "services")]
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_every_stage_package_that_exists_is_named_in_the_contracts():
    # training is named by its modules (`services.training.**`) until it exists, since
    # import-linter refuses a missing module; once it does, its __init__ must be covered too.
    contracts = _contracts(ROOT / "pyproject.toml")
    framework_free = contracts["stages-framework-free"]["source_modules"]
    for stage in STAGES:
        if (ROOT / "services" / stage / "__init__.py").exists():
            assert f"services.{stage}" in framework_free, stage


# --- a seeded package: each rule can fail ---------------------------------------------------

SEEDED = "seeded"
# A skeleton that keeps every contract: one module per package, the exceptions the contracts
# allow in use (the renderer as a library, training's evaluator on planner's world and rubric,
# the LLM translator reading settings).
SKELETON = {
    "api/routes.py": "import fastapi\nimport seeded.workers.tasks\nimport seeded.store.repo\n",
    "workers/tasks.py": "import celery\nimport seeded.planner.tamp\nimport seeded.settings\n",
    "cli/main.py": "import typer\nimport seeded.workers.tasks\n",
    "store/repo.py": "import minio\nimport sqlalchemy\nimport seeded.core.model\n",
    "settings.py": "import sqlalchemy\n",
    "reconstruction/sfm.py": "import seeded.renderer.raster\nimport seeded.robots.kinematics\n",
    "planner/tamp.py": "import seeded.scene.compose\n",
    "planner/sim/world.py": "import seeded.robots.kinematics\n",
    "planner/taskspec/rubric.py": "import seeded.core.model\n",
    "planner/taskspec/translators/llm.py": "def load():\n    import seeded.settings\n",
    "dataset/writer.py": "import seeded.renderer.raster\n",
    "training/evaluate.py": (
        "import seeded.planner.sim.world\nimport seeded.planner.taskspec.rubric\n"
        "import seeded.renderer.raster\n"
    ),
    "renderer/raster.py": "import seeded.assets.library\n",
    "scene/compose.py": "import seeded.assets.library\nimport seeded.robots.kinematics\n",
    "synthetic/capture.py": "import seeded.assets.library\nimport seeded.robots.kinematics\n",
    "robots/kinematics.py": "import seeded.core.model\n",
    "assets/library.py": "import seeded.core.model\n",
    "core/model.py": "import math\n",
}


def write_seeded_package(root: Path, extra: dict[str, str] | None = None) -> Path:
    """The skeleton (plus `extra` lines appended to its modules) under root/seeded, and a
    pyproject.toml holding the project's [tool.importlinter] with services renamed; returns
    the config's path."""
    files = dict(SKELETON)
    for name, text in (extra or {}).items():
        files[name] = files.get(name, "") + text
    for name, text in files.items():
        path = root / SEEDED / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for folder in [root / SEEDED, *(root / SEEDED).rglob("*")]:
        if folder.is_dir():
            (folder / "__init__.py").touch()
    config = root / "pyproject.toml"
    config.write_text(_importlinter_toml(ROOT / "pyproject.toml", SEEDED))
    return config


def _contracts(pyproject: Path) -> dict[str, dict]:
    section = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]
    return {c["id"]: c for c in section["contracts"]}


def _importlinter_toml(pyproject: Path, package: str) -> str:
    """The [tool.importlinter] section of `pyproject` with `services` renamed `package`."""
    def rename(value):
        if isinstance(value, str):
            return re.sub(r"\bservices\b", package, value)
        if isinstance(value, list):
            return [rename(v) for v in value]
        return value

    section = tomllib.loads(pyproject.read_text())["tool"]["importlinter"]
    lines = ["[tool.importlinter]"]
    lines += [f"{k} = {json.dumps(rename(v))}" for k, v in section.items() if k != "contracts"]
    for contract in section["contracts"]:
        lines.append("[[tool.importlinter.contracts]]")
        lines += [f"{k} = {json.dumps(rename(v))}" for k, v in contract.items()]
    return "\n".join(lines) + "\n"


def _name(contract_id: str) -> str:
    return _contracts(ROOT / "pyproject.toml")[contract_id]["name"]


def test_the_seeded_skeleton_keeps_every_contract(tmp_path):
    kept, report = lint_imports(write_seeded_package(tmp_path), pythonpath=tmp_path)
    assert kept, report


@pytest.mark.parametrize(
    ("module", "line", "contracts"),
    [
        # a stage importing another stage, at the top and inside a function
        ("reconstruction/sfm.py", "import seeded.planner.tamp\n", {"stages-independent"}),
        ("dataset/writer.py", "def f():\n    from seeded.planner import tamp\n",
         {"stages-independent"}),
        ("training/evaluate.py", "import seeded.planner.tamp\n", {"stages-independent"}),
        ("planner/tamp.py", "import seeded.renderer.raster\n", {"planner-without-renderer"}),
        # core importing anything of ours (a stage: every stage now reaches planner through it)
        ("core/model.py", "import seeded.planner.tamp\n",
         {"core-alone", "layers", "stages-independent"}),
        ("core/model.py", "import seeded.robots.kinematics\n", {"core-alone", "layers"}),
        # a lower layer importing a higher one
        ("robots/kinematics.py", "import seeded.scene.compose\n", {"layers"}),
        ("renderer/raster.py", "import seeded.reconstruction.sfm\n",
         {"layers", "stages-independent"}),
        ("scene/compose.py", "import seeded.synthetic.capture\n", {"layers"}),
        ("store/repo.py", "import seeded.workers.tasks\n", {"layers"}),
        ("planner/tamp.py", "import seeded.settings\n",
         {"layers", "stages-framework-free"}),
        ("settings.py", "import seeded.core.model\n", {"settings-alone"}),
        # stages and the domain below them on the frameworks
        ("reconstruction/sfm.py", "import celery\n", {"stages-framework-free"}),
        ("training/evaluate.py", "import fastapi\n", {"stages-framework-free"}),
        ("dataset/writer.py", "from seeded.store import repo\n",
         {"stages-framework-free", "layers"}),
        ("synthetic/capture.py", "import typer\n", {"domain-framework-free"}),
        ("core/model.py", "import sqlalchemy\n",
         {"domain-framework-free", "stages-framework-free"}),
    ],
)
def test_a_seeded_violation_breaks_its_contract(tmp_path, module, line, contracts):
    kept, report = lint_imports(write_seeded_package(tmp_path, {module: line}),
                                pythonpath=tmp_path)
    assert not kept
    assert broken_contracts(report) == {_name(c) for c in contracts}, report


def test_a_new_top_level_package_must_be_given_a_layer(tmp_path):
    kept, report = lint_imports(write_seeded_package(tmp_path, {"extra/thing.py": ""}),
                                pythonpath=tmp_path)
    assert not kept
    assert "seeded.extra" in report, report


def test_a_seeded_cycle_is_reported_with_its_lines(tmp_path, monkeypatch):
    write_seeded_package(tmp_path, {
        "robots/registry.py": "import math\nimport seeded.robots.builtin\n",
        "robots/builtin.py": "def get():\n    from seeded.robots import registry\n",
        "scene/compose.py": "import seeded.scene.validate\n",
        "scene/validate.py": "import seeded.scene.bodies\n",
        "scene/bodies.py": "import seeded.scene.compose\n",
    })
    monkeypatch.syspath_prepend(str(tmp_path))
    graph = grimp.build_graph(SEEDED, cache_dir=None)
    cycles = find_import_cycles(graph, SEEDED)
    assert cycles == [
        ["seeded.robots.builtin", "seeded.robots.registry"],
        ["seeded.scene.bodies", "seeded.scene.compose", "seeded.scene.validate"],
    ]
    assert describe_cycle(graph, cycles[0], tmp_path) == (
        "seeded.robots.builtin -> seeded.robots.registry (seeded/robots/builtin.py:2)"
        " -> seeded.robots.builtin (seeded/robots/registry.py:2)"
    )
