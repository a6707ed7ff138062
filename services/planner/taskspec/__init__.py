"""Task specification: the fixed predicate vocabulary, ground atoms and their grammar, the
initial symbolic state derived from the scene, and the staged success rubric evaluated over
recorded simulator frames. Robot base frame, meters, wxyz throughout."""

from services.planner.taskspec.atoms import Atom, TaskSpecError, check_atom
from services.planner.taskspec.recording import SimFrame, record_frame, view_of
from services.planner.taskspec.rubric import (
    CHECKERS,
    CheckerCall,
    Rubric,
    RubricResult,
    RubricStage,
    compile_rubric,
    default_rubric,
    evaluate_rubric,
)
from services.planner.taskspec.state import initial_state
from services.planner.taskspec.vocabulary import (
    VOCABULARY,
    ArgType,
    BodyState,
    Predicate,
    Tolerances,
    WorldView,
    evaluate_atom,
    object_types,
)

__all__ = [
    "CHECKERS",
    "VOCABULARY",
    "ArgType",
    "Atom",
    "BodyState",
    "CheckerCall",
    "Predicate",
    "Rubric",
    "RubricResult",
    "RubricStage",
    "SimFrame",
    "TaskSpecError",
    "Tolerances",
    "WorldView",
    "check_atom",
    "compile_rubric",
    "default_rubric",
    "evaluate_atom",
    "evaluate_rubric",
    "initial_state",
    "object_types",
    "record_frame",
    "view_of",
]
