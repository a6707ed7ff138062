"""Unit tests of `dream dataset pull` (services/cli/dataset.py) against a small real HTTP server
playing a hostile API: listed paths that leave `--to` (`..`, absolute, through a link) and URLs
that are not http(s) or a file of the local store are refused by name, nothing written."""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
from typer.testing import CliRunner

from services.cli.main import app as dream
from services.settings import get_settings

DATA = b"parquet bytes"


class FakeDatasetApi:
    """Serves GET /v1/jobs/J/dataset with `self.files` and GET /blob with DATA."""

    def __init__(self) -> None:
        self.files: list[dict] = []
        api = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                if self.path == "/v1/jobs/J/dataset":
                    body = json.dumps({"repo_id": "dream/J", "episodes": 1, "frames": 2,
                                       "files": api.files}).encode()
                elif self.path == "/blob":
                    body = DATA
                else:
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"

    def entry(self, path: str, url: str | None = None) -> dict:
        return {"path": path, "size": len(DATA), "sha256": hashlib.sha256(DATA).hexdigest(),
                "url": url or self.url + "/blob"}


@pytest.fixture
def api(tmp_path: Path, monkeypatch) -> Iterator[FakeDatasetApi]:
    monkeypatch.setenv("DREAM_DATABASE_URL", f"sqlite:///{tmp_path / 'db.sqlite'}")
    monkeypatch.setenv("DREAM_STORE_DIR", str(tmp_path / "store"))
    monkeypatch.delenv("DREAM_S3_ENDPOINT", raising=False)
    get_settings.cache_clear()
    server = FakeDatasetApi()
    thread = threading.Thread(target=server.server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.server.shutdown()
    server.server.server_close()
    get_settings.cache_clear()


def pull(api: FakeDatasetApi, to: Path):
    return CliRunner().invoke(
        dream, ["dataset", "pull", "J", "--to", str(to), "--api", api.url, "--key", "k"]
    )


def files_under(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file()) if path.exists() else []


def test_a_listing_of_http_files_is_pulled_and_checked(api, tmp_path):
    api.files = [api.entry("meta/info.json"), api.entry("data/chunk-000/file-000.parquet")]
    result = pull(api, tmp_path / "out")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "out" / "data/chunk-000/file-000.parquet").read_bytes() == DATA


@pytest.mark.parametrize(
    "hostile", ["../escape.txt", "data/../../escape.txt", "ABSOLUTE", "..\\escape.txt", "", "."]
)
def test_a_path_leaving_to_is_refused_by_name_and_nothing_is_written(api, tmp_path, hostile):
    if hostile == "ABSOLUTE":
        hostile = str(tmp_path / "escape.txt")
    # A good file listed first: nothing at all is written when any entry is refused.
    api.files = [api.entry("meta/info.json"), api.entry(hostile)]
    result = pull(api, tmp_path / "out")
    assert result.exit_code == 1
    assert f"file path {hostile!r} would land outside --to" in result.output
    assert files_under(tmp_path) == []


def test_a_path_through_a_link_out_of_to_is_refused(api, tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "out" / "data").symlink_to(tmp_path / "elsewhere")
    api.files = [api.entry("data/file.parquet")]
    result = pull(api, tmp_path / "out")
    assert result.exit_code == 1
    assert "'data/file.parquet' would land outside --to" in result.output
    assert files_under(tmp_path / "elsewhere") == []


@pytest.mark.parametrize(
    "url", ["ftp://example.com/blob", "file:///etc/passwd", "gopher://x/blob", "http:///blob",
            "file://otherhost/store/x"]
)
def test_a_url_that_is_not_http_or_the_local_store_is_refused(api, tmp_path, url):
    api.files = [api.entry("meta/info.json", url)]
    result = pull(api, tmp_path / "out")
    assert result.exit_code == 1
    assert f"URL {url!r}" in result.output
    assert files_under(tmp_path / "out") == []


def test_a_file_url_of_the_local_store_is_copied_and_one_beside_it_refused(api, tmp_path):
    store = tmp_path / "store" / "datasets" / "t" / "J"
    store.mkdir(parents=True)
    (store / "info.json").write_bytes(DATA)
    (tmp_path / "secret").write_bytes(DATA)
    api.files = [api.entry("meta/info.json", (store / "info.json").as_uri())]
    assert pull(api, tmp_path / "out").exit_code == 0
    assert (tmp_path / "out" / "meta/info.json").read_bytes() == DATA
    # The same store directory named through `..`: resolved first, then refused.
    sneaky = (store / "info.json").as_uri().replace("/store/", "/store/../")
    api.files = [api.entry("meta/secret", sneaky.replace("datasets/t/J/info.json", "secret"))]
    result = pull(api, tmp_path / "out2")
    assert result.exit_code == 1 and "is not a file of the local store" in result.output
