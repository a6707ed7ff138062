"""Translators from a language instruction to a task-spec draft: the shared interface (base),
the deterministic offline parser, the LLM translator, and the registry by name."""

from __future__ import annotations

from typing import Any

from services.planner.taskspec.translators.base import (
    DEFAULT_TRANSLATOR,
    TRANSLATORS,
    TaskSpecDraft,
    Translator,
    TranslatorRejected,
    TranslatorUnavailable,
)
from services.planner.taskspec.translators.llm import LLMTranslator
from services.planner.taskspec.translators.offline import OfflineTranslator


def get_translator(name: str = DEFAULT_TRANSLATOR, settings: Any = None) -> Translator:
    """The translator called `name`: "offline" (deterministic, no network; the default) or
    "llm" (an OpenAI-compatible chat endpoint configured from `settings`: llm_base_url,
    llm_model, llm_api_key). Raises ValueError for an unknown name."""
    if name == "offline":
        return OfflineTranslator()
    if name == "llm":
        return LLMTranslator.from_settings(settings)
    raise ValueError(f"unknown translator {name!r}; known: {', '.join(TRANSLATORS)}")


__all__ = [
    "DEFAULT_TRANSLATOR",
    "TRANSLATORS",
    "LLMTranslator",
    "OfflineTranslator",
    "TaskSpecDraft",
    "Translator",
    "TranslatorRejected",
    "TranslatorUnavailable",
    "get_translator",
]
