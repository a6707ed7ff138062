"""Unit tests of the LLM translator (services/planner/taskspec/translators/llm.py) against a tiny
chat-completions server on loopback that plays recorded replies: the request (model, JSON
response format, prompt contents, bearer key), strict reply parsing that fails closed on
every malformed reply, retries on 5xx/429/timeouts, and settings handling."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from types import SimpleNamespace

import pytest
from pydantic import SecretStr

from services.core.manifest import parse_manifest
from services.core.scene import SceneDescription
from services.planner.taskspec.atoms import TaskSpecError
from services.planner.taskspec.rubric import CHECKERS, default_rubric
from services.planner.taskspec.spec import build_task_spec
from services.planner.taskspec.translators import (
    TranslatorRejected,
    TranslatorUnavailable,
    get_translator,
)
from services.planner.taskspec.translators.llm import (
    DEFAULT_MODEL,
    LLMTranslator,
    extract_json,
    parse_reply,
)
from services.planner.taskspec.vocabulary import VOCABULARY
from services.scene.compose import compose_scene
from tests.factories.paths import REPO_ROOT

ROOT = REPO_ROOT
KEY = "sk-test-0123456789abcdef"
GOOD = {"goals": ["On(banana, red_plate)", "On(peach, red_plate)"], "rubric": None}


def fruit_scene() -> SceneDescription:
    data = json.loads((ROOT / "examples" / "fruit_packing" / "manifest.json").read_text())
    return compose_scene(parse_manifest(data))


def chat(content: str, finish_reason: str = "stop") -> dict:
    message = {"role": "assistant", "content": content}
    return {"choices": [{"index": 0, "message": message, "finish_reason": finish_reason}]}


@dataclass
class Reply:
    """One recorded answer: HTTP status, JSON body (or raw text), a delay before answering."""

    body: dict | str
    status: int = 200
    delay_s: float = 0.0
    headers: dict[str, str] = field(default_factory=dict)


class ChatServer:
    """Chat-completions stand-in on 127.0.0.1: answers POSTs with the queued replies in
    order (the last one repeats) and records each request's headers and JSON body."""

    def __init__(self, replies: list[Reply]) -> None:
        self.replies = list(replies)
        self.requests: list[tuple[dict[str, str], dict]] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                server.requests.append((dict(self.headers), body | {"_path": self.path}))
                reply = server.replies.pop(0) if len(server.replies) > 1 else server.replies[0]
                time.sleep(reply.delay_s)
                data = reply.body if isinstance(reply.body, str) else json.dumps(reply.body)
                try:
                    self.send_response(reply.status)
                    self.send_header("Content-Type", "application/json")
                    for key, value in reply.headers.items():
                        self.send_header(key, value)
                    self.send_header("Content-Length", str(len(data.encode())))
                    self.end_headers()
                    self.wfile.write(data.encode())
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client timed out and hung up, as the test intends

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.01,), daemon=True)
        self.thread.start()

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def serve() -> Iterator:
    """serve(*replies, **translator_kwargs) -> (LLMTranslator, ChatServer)."""
    servers: list[ChatServer] = []

    def start(*replies: Reply, **kwargs):
        server = ChatServer(list(replies))
        servers.append(server)
        options = {"api_key": KEY, "timeout_s": 2.0, "max_attempts": 3, "backoff_s": 0.01}
        options.update(kwargs)
        return LLMTranslator(base_url=server.base_url, **options), server

    yield start
    for server in servers:
        server.close()


# --- the request ----------------------------------------------------------------------------


def test_request_carries_model_json_format_key_and_a_complete_prompt(serve):
    translator, server = serve(Reply(chat(json.dumps(GOOD))))
    scene = fruit_scene()
    draft = translator.translate("put the fruits on the plate", scene)
    assert draft.goals == GOOD["goals"]
    assert draft.rubric is None
    assert draft.notes["model"] == DEFAULT_MODEL

    ((headers, body),) = server.requests
    assert body["_path"] == "/v1/chat/completions"
    assert headers["Authorization"] == f"Bearer {KEY}"
    assert body["model"] == "gpt-4o-mini"
    assert body["response_format"] == {"type": "json_object"}
    assert body["temperature"] == 0
    system, user = body["messages"]
    assert system["role"] == "system" and user["role"] == "user"
    assert "put the fruits on the plate" in user["content"]
    prompt = system["content"]
    for predicate in VOCABULARY.values():
        assert predicate.signature() in prompt
    assert "On(movable, support)" in prompt and "In(movable, container)" in prompt
    assert len(CHECKERS) == 13
    for checker in CHECKERS.values():
        assert checker.signature() in prompt
    assert "banana: category fruit, colour yellow, size 0.180 x 0.048 x 0.031 m, movable" in prompt
    assert "red_plate: category plate, colour red" in prompt
    assert "table: the support surface" in prompt


def test_no_key_sends_no_authorization_header(serve):
    translator, server = serve(Reply(chat(json.dumps(GOOD))), api_key=None)
    translator.translate("put the fruits on the plate", fruit_scene())
    assert "Authorization" not in server.requests[0][0]


# --- reply parsing ----------------------------------------------------------------------------


def test_a_fenced_json_reply_is_accepted(serve):
    fenced = "```json\n" + json.dumps(GOOD, indent=2) + "\n```"
    translator, _ = serve(Reply(chat(fenced)))
    assert translator.translate("x", fruit_scene()).goals == GOOD["goals"]


def test_a_reply_rubric_is_compiled_and_used_by_the_spec(serve):
    scene = fruit_scene()
    from services.planner.taskspec.atoms import Atom

    goals = [Atom.parse(g) for g in GOOD["goals"]]
    rubric = default_rubric(goals, scene).to_json()
    stages = rubric["stages"][:1] + [s for s in rubric["stages"] if s["checker"] == "on"]
    reply = {"goals": GOOD["goals"], "rubric": stages}
    translator, _ = serve(Reply(chat(json.dumps(reply))))
    spec = build_task_spec("put the fruits on the plate", scene, translator=translator)
    assert spec.translator == "llm"
    assert [s.name for s in spec.rubric.stages] == [s["name"] for s in stages]


MALFORMED = [
    ("wrong-arity", json.dumps({"goals": ["On(banana)"]}), "takes 2 argument(s)"),
    (
        "unknown-predicate",
        json.dumps({"goals": ["Inside(banana, red_plate)"]}),
        "unknown predicate",
    ),
    ("unknown-object", json.dumps({"goals": ["On(apple, red_plate)"]}), "unknown object 'apple'"),
    ("wrong-type", json.dumps({"goals": ["In(banana, red_plate)"]}), "must be container"),
    ("not-an-atom", json.dumps({"goals": ["banana on plate"]}), "cannot parse"),
    (
        "goal-not-string",
        json.dumps({"goals": [{"On": ["banana", "red_plate"]}]}),
        "must be a string",
    ),
    ("no-goals", json.dumps({"goals": []}), "non-empty list"),
    ("goals-missing", json.dumps({"rubric": None}), "non-empty list"),
    ("extra-field", json.dumps(GOOD | {"reasoning": "easy"}), "unexpected field(s) reasoning"),
    ("invalid-json", '{"goals": ["On(banana, red_plate)"', "not valid JSON"),
    ("json-array", json.dumps(GOOD["goals"]), "got an array"),
    ("prose-before", "Sure! Here it is: " + json.dumps(GOOD), "got prose"),
    ("prose-after", json.dumps(GOOD) + "\nHope this helps!", "not valid JSON"),
    ("prose-around-fence", "Here:\n```json\n" + json.dumps(GOOD) + "\n```", "got prose"),
    ("fence-then-prose", "```json\n" + json.dumps(GOOD) + "\n```\nDone.", "text around"),
    ("two-objects", json.dumps(GOOD) + json.dumps(GOOD), "not valid JSON"),
    (
        "bad-rubric",
        json.dumps(GOOD | {"rubric": [{"name": "s", "checker": "teleported", "args": []}]}),
        "unknown checker 'teleported'",
    ),
    (
        "rubric-unknown-object",
        json.dumps(GOOD | {"rubric": [{"name": "s", "checker": "grasped", "args": ["apple"]}]}),
        "apple",
    ),
    ("empty", "   ", "reply is empty"),
]


@pytest.mark.parametrize(
    ("content", "reason"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_replies_fail_closed_with_a_reason(serve, content, reason):
    translator, server = serve(Reply(chat(content)))
    with pytest.raises(TaskSpecError) as exc:
        translator.translate("put the fruits on the plate", fruit_scene())
    assert reason in str(exc.value)
    assert len(server.requests) == 1  # a malformed answer is not retried


def test_a_cut_off_reply_fails_closed(serve):
    translator, _ = serve(Reply(chat(json.dumps(GOOD), finish_reason="length")))
    with pytest.raises(TaskSpecError, match="cut off"):
        translator.translate("x", fruit_scene())


def test_extract_json_takes_only_the_whole_reply():
    assert extract_json(' \n{"goals": []}\n ') == {"goals": []}
    assert extract_json('```\n{"goals": []}\n```') == {"goals": []}
    with pytest.raises(TaskSpecError, match="prose"):
        extract_json('The answer is {"goals": []}')


def test_parse_reply_checks_against_the_scene_not_just_the_grammar():
    scene = fruit_scene()
    assert parse_reply(json.dumps(GOOD), scene).goals == GOOD["goals"]
    with pytest.raises(TaskSpecError) as exc:
        parse_reply(json.dumps({"goals": ["On(banana, red_plate)", "On(peach)"]}), scene)
    assert exc.value.errors[0]["path"] == "goals[1]"


# --- retries --------------------------------------------------------------------------------


def test_a_server_error_is_retried_then_succeeds(serve):
    translator, server = serve(
        Reply({"error": "overloaded"}, status=500), Reply(chat(json.dumps(GOOD)))
    )
    assert translator.translate("x", fruit_scene()).goals == GOOD["goals"]
    assert len(server.requests) == 2


def test_rate_limits_are_retried_honouring_retry_after(serve):
    translator, server = serve(
        Reply({"error": "slow down"}, status=429, headers={"Retry-After": "0.05"}),
        Reply(chat(json.dumps(GOOD))),
    )
    started = time.monotonic()
    assert translator.translate("x", fruit_scene()).goals == GOOD["goals"]
    assert len(server.requests) == 2
    assert time.monotonic() - started >= 0.05


def test_retries_are_bounded(serve):
    translator, server = serve(Reply({"error": "down"}, status=503), max_attempts=3)
    with pytest.raises(TranslatorUnavailable, match="failed 3 time"):
        translator.translate("x", fruit_scene())
    assert len(server.requests) == 3


def test_a_timeout_is_retried_then_succeeds(serve):
    translator, server = serve(
        Reply(chat(json.dumps(GOOD)), delay_s=1.0), Reply(chat(json.dumps(GOOD))), timeout_s=0.2
    )
    assert translator.translate("x", fruit_scene()).goals == GOOD["goals"]
    assert len(server.requests) == 2


def test_persistent_timeouts_fail_as_unavailable(serve):
    translator, server = serve(
        Reply(chat(json.dumps(GOOD)), delay_s=1.0), timeout_s=0.15, max_attempts=2
    )
    with pytest.raises(TranslatorUnavailable, match="timed out"):
        translator.translate("x", fruit_scene())
    assert len(server.requests) == 2


def test_an_unreachable_endpoint_fails_as_unavailable():
    # A port nothing listens on: connection refused, retried, then unavailable.
    server = ThreadingHTTPServer(("127.0.0.1", 0), BaseHTTPRequestHandler)
    port = server.server_address[1]
    server.server_close()
    translator = LLMTranslator(base_url=f"http://127.0.0.1:{port}/v1", max_attempts=2, backoff_s=0)
    with pytest.raises(TranslatorUnavailable, match="transport error"):
        translator.translate("x", fruit_scene())


def test_client_errors_are_not_retried_and_never_echo_the_key(serve):
    translator, server = serve(Reply({"error": {"message": "invalid api key"}}, status=401))
    with pytest.raises(TranslatorRejected, match="HTTP 401") as exc:
        translator.translate("x", fruit_scene())
    assert len(server.requests) == 1
    assert KEY not in str(exc.value)


def test_a_non_chat_answer_is_rejected(serve):
    translator, _ = serve(Reply({"result": "ok"}))
    with pytest.raises(TranslatorRejected, match="did not answer like chat completions"):
        translator.translate("x", fruit_scene())


# --- settings and secrecy -------------------------------------------------------------------


def test_the_key_is_never_logged_or_shown(serve, caplog):
    translator, _ = serve(Reply({"error": "x"}, status=500), Reply(chat(json.dumps(GOOD))))
    with caplog.at_level(logging.DEBUG):
        translator.translate("x", fruit_scene())
    assert caplog.records  # the attempts are logged...
    assert KEY not in caplog.text  # ...without the key
    assert KEY not in repr(translator)


def test_from_settings_reads_the_llm_fields_and_secret_keys():
    settings = SimpleNamespace(
        llm_base_url="http://127.0.0.1:9/v1/", llm_model="local-model", llm_api_key=SecretStr(KEY)
    )
    translator = LLMTranslator.from_settings(settings)
    assert translator.base_url == "http://127.0.0.1:9/v1"
    assert translator.model == "local-model"
    assert translator.api_key == KEY
    defaults = LLMTranslator.from_settings(SimpleNamespace(llm_base_url="", llm_api_key=None))
    assert defaults.base_url == "https://api.openai.com/v1"
    assert defaults.model == "gpt-4o-mini"
    assert defaults.api_key is None
    assert LLMTranslator.from_settings(settings, model="other").model == "other"
    assert isinstance(get_translator("llm", settings), LLMTranslator)
    with pytest.raises(ValueError, match="http"):
        LLMTranslator(base_url="ftp://example.org")


def test_build_task_spec_through_the_llm_translator(serve):
    _, server = serve(Reply(chat(json.dumps(GOOD))))
    settings = SimpleNamespace(llm_base_url=server.base_url, llm_model="m", llm_api_key=KEY)
    spec = build_task_spec(
        "put the fruits on the plate", fruit_scene(), translator="llm", settings=settings
    )
    assert spec.to_json()["goals"] == GOOD["goals"]
    assert spec.to_json()["translator"] == "llm"
    assert server.requests[0][1]["model"] == "m"
