"""The LLM translator: an OpenAI-compatible chat-completions endpoint, prompted with the fixed
vocabulary, the scene's objects and the thirteen rubric checkers, asked for JSON goals and an
optional rubric, and parsed strictly: anything malformed fails closed with a TaskSpecError.

Reply format: the whole message content must be one JSON object, or one ```json fenced block
holding one (the fence is all that is tolerated). Prose before or after the JSON is refused
rather than searched for an object, so the parser never has to guess which braces were meant.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from typing import Any

import httpx
from tenacity import (
    RetryCallState,
    Retrying,
    retry_if_exception_type,
    stop_after_attempt,
    wait_exponential,
)

from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import Atom, TaskSpecError, check_atom
from services.planner.taskspec.rubric import CHECKERS, compile_rubric
from services.planner.taskspec.translators.base import (
    TaskSpecDraft,
    TranslatorRejected,
    TranslatorUnavailable,
)
from services.planner.taskspec.vocabulary import VOCABULARY, object_types

log = logging.getLogger(__name__)

DEFAULT_BASE_URL = "https://api.openai.com/v1"
DEFAULT_MODEL = "gpt-4o-mini"
REPLY_KEYS = frozenset({"goals", "rubric"})
# Only the whole content as one fenced block: ```json\n{...}\n``` (language tag optional).
_FENCE = re.compile(r"\A```(?:json|JSON)?[ \t]*\n(.*)\n[ \t]*```\Z", re.DOTALL)

SYSTEM_PROMPT = """\
You translate one robot manipulation instruction into a task specification over a FIXED \
vocabulary. You only select and instantiate the predicates and checkers listed below, with \
the object names listed below; you never invent predicates, checkers or objects.

Reply with exactly one JSON object and nothing else:
{"goals": ["Pred(arg, ...)", ...], "rubric": {"stages": [...]} or null}
- goals: the atoms that must hold when the task is done, as strings, in the order the robot \
should achieve them (a tower bottom-up).
- rubric: null to use the default pick-and-place rubric for the goals, or an ordered list of \
stages, each {"name": str, "checker": str, "args": [...], "fail_if": [{"checker": str, \
"args": [...], "negated": bool}], "within_s": number or null, "must_hold_at_end": bool}. \
fail_if conditions abort the episode while the stage is pending (negated: when the checker \
does NOT hold).
Argument types: movable (an object the robot can pick up), surface (things can be placed on \
it), container (things can be placed inside it), support (a surface, a container or a \
movable object: what On's second argument must be), any (any object or the support). Lengths in \
meters, angles as named, speeds in m/s, regions as {"x": [lo, hi], "y": [lo, hi]} meters in \
the robot base frame. Put an object into a container with In, onto anything else with On. \
Movable, Surface, Container and HandEmpty describe the scene and are never goals. A rubric \
you give must check every goal with a stage of the matching checker (on for On, inside for \
In, grasped or lifted for Holding, upright for Upright). Output that breaks any of these \
rules is rejected.
"""


@dataclass
class LLMTranslator:
    """Chat-completions client with bounded retries: timeouts, connection errors, 429 and 5xx
    are retried with exponential backoff (backoff_s * 2**n, at most max_backoff_s, or the
    server's Retry-After when longer) up to max_attempts; other 4xx are not retried. The key
    is sent as a bearer token only, and never logged or shown in repr."""

    base_url: str = DEFAULT_BASE_URL
    model: str = DEFAULT_MODEL
    api_key: str | None = field(default=None, repr=False)
    timeout_s: float = 30.0
    max_attempts: int = 4
    backoff_s: float = 0.5
    max_backoff_s: float = 8.0
    temperature: float = 0.0
    name: str = field(default="llm", init=False)

    def __post_init__(self) -> None:
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"LLM base URL must be http(s)://..., got {self.base_url!r}")
        if self.timeout_s <= 0 or self.max_attempts < 1 or self.backoff_s < 0:
            raise ValueError("timeout_s must be > 0, max_attempts >= 1 and backoff_s >= 0")
        self.base_url = self.base_url.rstrip("/")

    @classmethod
    def from_settings(cls, settings: Any = None, **overrides: Any) -> LLMTranslator:
        """From a settings-like object (llm_base_url, llm_model, llm_api_key, optionally
        llm_timeout_s, llm_max_attempts; absent or empty ones keep the defaults; the key may
        be a pydantic SecretStr), with explicit keyword overrides on top. Without settings,
        the project's get_settings()."""
        if settings is None:
            # Here only: settings are passed in as data; services.settings pulls in sqlalchemy.
            from services.settings import get_settings

            settings = get_settings()
        values: dict[str, Any] = {}
        for attr, key in (
            ("llm_base_url", "base_url"),
            ("llm_model", "model"),
            ("llm_api_key", "api_key"),
            ("llm_timeout_s", "timeout_s"),
            ("llm_max_attempts", "max_attempts"),
        ):
            value = getattr(settings, attr, None)
            if hasattr(value, "get_secret_value"):
                value = value.get_secret_value()
            if value not in (None, ""):
                values[key] = value
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)

    # -- the translator --------------------------------------------------------------------

    def translate(self, instruction: str, scene: SceneDescription) -> TaskSpecDraft:
        messages = build_messages(instruction, scene)
        content = self.complete(messages)
        draft = parse_reply(content, scene)
        return TaskSpecDraft(
            goals=draft.goals,
            rubric=draft.rubric,
            notes={"model": self.model, "base_url": self.base_url},
        )

    def complete(self, messages: list[dict[str, str]]) -> str:
        """The assistant message content for `messages` (JSON response format requested)."""
        body = {
            "model": self.model,
            "messages": messages,
            "temperature": self.temperature,
            "response_format": {"type": "json_object"},
        }
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        url = f"{self.base_url}/chat/completions"
        retrying = Retrying(
            stop=stop_after_attempt(self.max_attempts),
            wait=self._wait,
            retry=retry_if_exception_type(_Retryable),
            reraise=True,
        )
        try:
            with httpx.Client(timeout=self.timeout_s) as client:
                for attempt in retrying:
                    with attempt:
                        number = attempt.retry_state.attempt_number
                        log.info("taskspec: %s model=%s attempt %d", url, self.model, number)
                        response = _post(client, url, body, headers)
        except _Retryable as exc:
            raise TranslatorUnavailable(
                f"LLM endpoint {url} failed {self.max_attempts} time(s); last: {exc}"
            ) from None
        return _content(response, url)

    def _wait(self, state: RetryCallState) -> float:
        backoff = wait_exponential(multiplier=self.backoff_s, max=self.max_backoff_s)(state)
        exc = state.outcome.exception() if state.outcome else None
        retry_after = getattr(exc, "retry_after", None) or 0.0
        return min(max(backoff, retry_after), self.max_backoff_s)


class _Retryable(Exception):
    def __init__(self, message: str, retry_after: float | None = None) -> None:
        super().__init__(message)
        self.retry_after = retry_after


def _post(client: httpx.Client, url: str, body: dict, headers: dict) -> httpx.Response:
    try:
        response = client.post(url, json=body, headers=headers)
    except httpx.TimeoutException as exc:
        raise _Retryable(f"timed out ({type(exc).__name__})") from None
    except httpx.TransportError as exc:
        raise _Retryable(f"transport error ({type(exc).__name__}: {exc})") from None
    status = response.status_code
    if status == 429 or status >= 500:
        raise _Retryable(f"HTTP {status}", _retry_after(response))
    if status >= 400:
        raise TranslatorRejected(
            f"LLM endpoint {url} refused the request: HTTP {status} {_snippet(response.text)}"
        )
    return response


def _retry_after(response: httpx.Response) -> float | None:
    try:
        return max(0.0, float(response.headers.get("retry-after", "")))
    except ValueError:
        return None


def _snippet(text: str, limit: int = 200) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit] + "..."


def _content(response: httpx.Response, url: str) -> str:
    """choices[0].message.content of a chat-completions response."""
    try:
        data = response.json()
        choice = data["choices"][0]
        content = choice["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError):
        raise TranslatorRejected(
            f"LLM endpoint {url} did not answer like chat completions: {_snippet(response.text)}"
        ) from None
    if choice.get("finish_reason") == "length":
        raise TaskSpecError.at("reply", "the model's reply was cut off (finish_reason=length)")
    if not isinstance(content, str) or not content.strip():
        raise TaskSpecError.at("reply", "the model's reply is empty")
    return content


# --- the prompt -----------------------------------------------------------------------------


def build_messages(instruction: str, scene: SceneDescription) -> list[dict[str, str]]:
    """System prompt (vocabulary, checkers, objects) and the instruction as the user turn."""
    types = object_types(scene)
    predicates = "\n".join(f"- {p.signature()}: {p.description}" for p in VOCABULARY.values())
    checkers = "\n".join(f"- {c.signature()}: {c.description}" for c in CHECKERS.values())
    objects = [
        f"- {scene.support.name}: the support surface (table); types: "
        f"{', '.join(sorted(types[scene.support.name] - {'any'}))}"
    ]
    for obj in scene.objects:
        size = " x ".join(f"{v:.3f}" for v in obj.size_m)
        kinds = ", ".join(sorted(types[obj.name] - {"any"})) or "none"
        objects.append(
            f"- {obj.name}: category {obj.category}, colour {obj.color or 'unknown'}, "
            f"size {size} m, {'movable' if obj.movable else 'fixed'}; types: {kinds}"
        )
    system = (
        f"{SYSTEM_PROMPT}\nPredicates (name(argument types): meaning):\n{predicates}\n\n"
        f"Rubric checkers (name(argument: type)):\n{checkers}\n\n"
        f"Objects in the scene (use these names exactly):\n" + "\n".join(objects)
    )
    return [
        {"role": "system", "content": system},
        {"role": "user", "content": f"Instruction: {instruction.strip()}"},
    ]


# --- the reply ------------------------------------------------------------------------------


def extract_json(content: str) -> dict[str, Any]:
    """The JSON object that is the whole reply (or the whole of one ```json fenced block).
    Raises TaskSpecError for anything else: prose around the JSON, several blocks, invalid
    JSON, or JSON that is not an object."""
    text = content.strip()
    if text.startswith("```"):
        match = _FENCE.match(text)
        if match is None:
            raise TaskSpecError.at(
                "reply", f"text around the fenced JSON block is refused: {_snippet(text, 120)!r}"
            )
        text = match.group(1).strip()
    if text.startswith("["):
        raise TaskSpecError.at("reply", "the reply must be a JSON object, got an array")
    if not text.startswith("{"):
        raise TaskSpecError.at(
            "reply", f"the reply must be one JSON object, got prose: {_snippet(text, 120)!r}"
        )
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TaskSpecError.at(
            "reply",
            f"the reply is not valid JSON ({exc.msg} at {exc.pos}): {_snippet(text, 120)!r}",
        ) from None
    if not isinstance(data, dict):
        raise TaskSpecError.at(
            "reply", f"the reply must be a JSON object, got {type(data).__name__}"
        )
    return data


def parse_reply(content: str, scene: SceneDescription) -> TaskSpecDraft:
    """A draft from the model's reply: {"goals": [atom text, ...], "rubric": stages or null},
    every goal parsed by the atom grammar and checked against the vocabulary and the scene,
    the rubric compiled against the scene. Fails closed (TaskSpecError with paths)."""
    data = extract_json(content)
    unknown = sorted(set(data) - REPLY_KEYS)
    if unknown:
        raise TaskSpecError.at(
            "reply", f"unexpected field(s) {', '.join(unknown)}; only goals and rubric are read"
        )
    goals = data.get("goals")
    if not isinstance(goals, list) or not goals:
        raise TaskSpecError.at("goals", "must be a non-empty list of atoms such as On(x, y)")
    atoms: list[Atom] = []
    for i, text in enumerate(goals):
        atom = Atom.parse(text, path=f"goals[{i}]")
        check_atom(atom, scene, path=f"goals[{i}]")
        atoms.append(atom)
    rubric = data.get("rubric")
    compiled = None if rubric is None else compile_rubric(rubric, scene).to_json()
    return TaskSpecDraft(goals=[str(a) for a in atoms], rubric=compiled)


__all__ = [
    "DEFAULT_BASE_URL",
    "DEFAULT_MODEL",
    "LLMTranslator",
    "build_messages",
    "extract_json",
    "parse_reply",
]
