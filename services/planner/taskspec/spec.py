"""The task specification of one instruction over one scene: the translator's goals, validated
against the vocabulary and the scene, the initial state derived from the scene alone, and the
staged rubric (the translator's, compiled, or the default for the goals). Fails closed."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.core.errors import InvalidInput
from services.core.manifest import WorkspaceManifest, parse_manifest
from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError, check_atom
from services.planner.taskspec.rubric import Rubric, compile_rubric, default_rubric
from services.planner.taskspec.state import initial_state
from services.planner.taskspec.translators import (
    DEFAULT_TRANSLATOR,
    TaskSpecDraft,
    Translator,
    get_translator,
)
from services.planner.taskspec.vocabulary import WorldView, evaluate_atom
from services.scene import validate_scene
from services.scene.compose import absolute_mesh_paths, compose_scene

# Predicates that describe the scene (types, the empty hand) and are never a task's goal.
STATE_ONLY_PREDICATES = frozenset({"Movable", "Surface", "Container", "HandEmpty"})
PLACEMENT_PREDICATES = frozenset({"On", "In"})
# Which rubric checkers confirm a goal of each predicate (first args must match the goal's).
GOAL_CHECKERS = {
    "On": ("on",),
    "In": ("inside",),
    "Holding": ("grasped", "lifted"),
    "Upright": ("upright",),
}


@dataclass(frozen=True)
class TaskSpec:
    """Goals and initial state as ground atoms, the compiled rubric, and provenance."""

    instruction: str
    goals: tuple[Atom, ...]
    initial_state: tuple[Atom, ...]
    rubric: Rubric
    translator: str

    def to_json(self) -> dict[str, Any]:
        """{"instruction", "goals": ["On(banana, red_plate)", ...], "initial_state": [...],
        "rubric": {"stages": [...]}, "translator": "offline" | "llm"}."""
        return {
            "instruction": self.instruction,
            "goals": [str(g) for g in self.goals],
            "initial_state": [str(a) for a in self.initial_state],
            "rubric": self.rubric.to_json(),
            "translator": self.translator,
        }


def task_spec_from_json(data: dict[str, Any], scene: SceneDescription) -> TaskSpec:
    """A TaskSpec written by TaskSpec.to_json, re-validated against `scene` (goals parse and
    name scene objects; the rubric compiles). Raises TaskSpecError when it does not."""
    if not isinstance(data, dict):
        raise TaskSpecError.at("spec", "must be a JSON object")
    goals = validate_goals(list(data.get("goals") or []), scene)
    rubric = compile_rubric(data.get("rubric"), scene)
    return TaskSpec(
        instruction=str(data.get("instruction", "")),
        goals=tuple(goals),
        initial_state=tuple(initial_state(scene)),
        rubric=rubric,
        translator=str(data.get("translator", "")),
    )


def build_task_spec(
    instruction: str,
    scene: SceneDescription,
    *,
    translator: str | Translator = DEFAULT_TRANSLATOR,
    settings: Any = None,
) -> TaskSpec:
    """Translate `instruction` over `scene` and validate the result: every goal parses and
    names a vocabulary predicate over scene objects of the right types; no object gets two
    destinations or rests on itself through a cycle; not every goal already holds at the
    scene's initial poses; the rubric compiles against the scene and checks every goal.
    `translator` is a registered name ("offline", "llm") or a Translator. Raises
    TaskSpecError with the reason (TranslatorUnavailable / TranslatorRejected when the LLM
    service fails)."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise TaskSpecError.at("instruction", "is empty")
    if isinstance(translator, str):
        try:
            translator = get_translator(translator, settings)
        except ValueError as exc:
            raise TaskSpecError.at("translator", str(exc)) from None
    draft = translator.translate(instruction, scene)
    if not isinstance(draft, TaskSpecDraft):
        raise TaskSpecError.at("translator", f"{translator.name} returned no TaskSpecDraft")
    goals = validate_goals(draft.goals, scene)
    if draft.rubric is None:
        rubric = default_rubric(goals, scene)
    else:
        rubric = compile_rubric(draft.rubric, scene)
        check_rubric_covers_goals(rubric, goals)
    return TaskSpec(
        instruction=instruction.strip(),
        goals=tuple(goals),
        initial_state=tuple(initial_state(scene)),
        rubric=rubric,
        translator=translator.name,
    )


def validate_goals(texts: Sequence[str], scene: SceneDescription) -> list[Atom]:
    """Goal atoms from their text, checked one by one (grammar, vocabulary, scene) and as a
    set; exact repeats are dropped. Raises TaskSpecError at goals[i]."""
    if isinstance(texts, str) or not isinstance(texts, Sequence) or not texts:
        raise TaskSpecError.at("goals", "must be a non-empty list of atoms")
    goals: list[Atom] = []
    for i, text in enumerate(texts):
        path = f"goals[{i}]"
        atom = Atom.parse(text, path=path)
        check_atom(atom, scene, path=path)
        if atom.predicate in STATE_ONLY_PREDICATES:
            raise TaskSpecError.at(path, f"{atom} describes the scene; it cannot be a goal")
        if atom not in goals:
            goals.append(atom)
    _check_consistent(goals)
    view = WorldView.from_scene(scene)
    if all(evaluate_atom(g, view) for g in goals):
        listed = ", ".join(str(g) for g in goals)
        raise TaskSpecError.at("goals", f"every goal already holds in the initial scene: {listed}")
    return goals


def _check_consistent(goals: list[Atom]) -> None:
    """One destination (On/In/Holding) per object, no support cycles, at most one held."""
    destination: dict[str, Atom] = {}
    for i, goal in enumerate(goals):
        if goal.predicate not in PLACEMENT_PREDICATES | {"Holding"}:
            continue
        x = goal.args[0]
        if x in destination:
            raise TaskSpecError.at(
                f"goals[{i}]", f"{goal} contradicts {destination[x]}: {x} cannot be in both"
            )
        destination[x] = goal
    held = [g for g in goals if g.predicate == "Holding"]
    if len(held) > 1:
        raise TaskSpecError.at("goals", f"one gripper cannot hold {', '.join(map(str, held))}")
    for start in destination:
        seen, x = [start], start
        while x in destination and destination[x].predicate in PLACEMENT_PREDICATES:
            x = destination[x].args[1]
            if x in seen:
                cycle = " -> ".join([*seen[seen.index(x) :], x])
                raise TaskSpecError.at("goals", f"the goals stack objects in a cycle: {cycle}")
            seen.append(x)


def check_rubric_covers_goals(rubric: Rubric, goals: list[Atom]) -> None:
    """A translator's own rubric must test every goal it claims: On/In/Holding/Upright need a
    stage whose checker confirms that goal; goals of other predicates have no checker, and
    the rubric is then taken as their test."""
    for i, goal in enumerate(goals):
        checkers = GOAL_CHECKERS.get(goal.predicate)
        if checkers is None:
            continue
        arity = 1 if goal.predicate in ("Holding", "Upright") else 2
        if not any(
            stage.checker in checkers and tuple(stage.args[:arity]) == goal.args[:arity]
            for stage in rubric.stages
        ):
            raise TaskSpecError.at(
                f"goals[{i}]",
                f"the rubric never checks {goal} (needs a {' or '.join(checkers)} stage)",
            )


# --- the stage: local files in, the spec out --------------------------------------------------


def read_workspace(path: str | Path) -> WorkspaceManifest | SceneDescription:
    """The workspace in a manifest.json (mesh paths made absolute against its directory) or a
    scene.json (as written by `dream scene compose`), not yet composed or validated. Raises
    InvalidInput."""
    path = Path(path)
    if not path.is_file():
        raise InvalidInput(f"no manifest or scene file at {path}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInput(f"{path} is not JSON: {exc}") from None
    if isinstance(data, dict) and "support" in data:
        try:
            return SceneDescription.model_validate(data)
        except ValueError as exc:
            raise InvalidInput(f"{path} is not a valid scene description: {exc}") from None
    return absolute_mesh_paths(parse_manifest(data), path.resolve().parent)


def validated_scene(workspace: WorkspaceManifest | SceneDescription) -> SceneDescription:
    """The scene of a workspace (a manifest is composed from the asset library), validated
    (reach, interpenetration, support, camera view). Raises InvalidInput."""
    scene = workspace if isinstance(workspace, SceneDescription) else compose_scene(workspace)
    validate_scene(scene)
    return scene


def load_scene(path: str | Path) -> SceneDescription:
    """The validated scene of a manifest.json (composed from the asset library) or of a
    scene.json (as written by `dream scene compose`). Raises InvalidInput."""
    return validated_scene(read_workspace(path))


@dataclass(frozen=True)
class TaskspecInputs:
    """The workspace (a manifest, composed here, or a composed scene) and the instruction
    (None: the manifest's, or the scene's)."""

    workspace: WorkspaceManifest | SceneDescription
    instruction: str | None = None


@dataclass(frozen=True)
class TaskspecParams:
    """The translator ("offline", "llm" or a Translator) and the settings an LLM translator
    reads (llm_base_url, llm_model, llm_api_key)."""

    translator: str | Translator = DEFAULT_TRANSLATOR
    settings: Any = None


@dataclass(frozen=True)
class TaskspecResult:
    """The validated scene and the task spec; `files()` are what the stage writes."""

    scene: SceneDescription
    spec: TaskSpec

    def spec_json(self) -> str:
        return json.dumps(self.spec.to_json(), indent=2) + "\n"

    def files(self) -> dict[str, bytes]:
        """{"spec.json": ..., "scene.json": ...}, the stage's outputs in upload order."""
        return {
            "spec.json": self.spec_json().encode(),
            "scene.json": (self.scene.model_dump_json(indent=2) + "\n").encode(),
        }


def run_taskspec(
    inputs: TaskspecInputs,
    params: TaskspecParams,
    *,
    progress: Callable[[float, str], None] | None = None,
) -> TaskspecResult:
    """The taskspec stage: compose and validate the scene, translate the instruction and
    validate the spec (build_task_spec). Raises InvalidInput / TaskSpecError with the reason."""
    report = progress or (lambda fraction, message: None)
    report(0.0, "composing the scene")
    scene = validated_scene(inputs.workspace)
    report(0.3, "translating the instruction")
    instruction = inputs.workspace.instruction if inputs.instruction is None else inputs.instruction
    spec = build_task_spec(
        instruction, scene, translator=params.translator, settings=params.settings
    )
    report(1.0, "task spec written")
    return TaskspecResult(scene, spec)


__all__ = [
    "TaskSpec",
    "TaskspecInputs",
    "TaskspecParams",
    "TaskspecResult",
    "build_task_spec",
    "check_rubric_covers_goals",
    "load_scene",
    "read_workspace",
    "run_taskspec",
    "task_spec_from_json",
    "validate_goals",
    "validated_scene",
]
