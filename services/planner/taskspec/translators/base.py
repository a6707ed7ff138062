"""What every translator shares: the Translator interface, the TaskSpecDraft it returns (goal
atoms as text plus an optional staged rubric as JSON), the translator errors and the names."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from services.core.errors import StageError, TransientError
from services.core.scene import SceneDescription

DEFAULT_TRANSLATOR = "offline"
TRANSLATORS = ("offline", "llm")


@dataclass(frozen=True)
class TaskSpecDraft:
    """What a translator proposes, before build_task_spec validates it against the scene:
    goal atoms as text ("On(banana, red_plate)") and, optionally, the rubric as the JSON that
    compile_rubric reads (None: the default rubric of the goals is used). `notes` say how the
    draft was made (JSON-able; never secrets)."""

    goals: list[str]
    rubric: Any = None
    notes: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Translator(Protocol):
    """Selects and instantiates vocabulary predicates for an instruction over a scene's
    objects; raises TaskSpecError when the instruction cannot be translated."""

    name: str

    def translate(self, instruction: str, scene: SceneDescription) -> TaskSpecDraft: ...


class TranslatorUnavailable(TransientError):
    """The translator's service could not be reached or kept failing (timeouts, 429, 5xx)
    after the bounded retries; a later attempt may succeed."""


class TranslatorRejected(StageError):
    """The translator's service refused the request (4xx other than 429: a wrong key, model
    or URL); retrying will not help until the configuration changes."""


__all__ = [
    "DEFAULT_TRANSLATOR",
    "TRANSLATORS",
    "TaskSpecDraft",
    "Translator",
    "TranslatorRejected",
    "TranslatorUnavailable",
]
