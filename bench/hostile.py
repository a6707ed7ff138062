"""Hostile inputs (issue 18) sent to a real API on real Postgres, Redis and MinIO: the time to
each 4xx and the API process's RSS peak while answering it, against a normal small upload and
a normal job submission measured on the same fresh API process; see bench/README.md."""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import os
import socket
import statistics
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

import httpx
import psutil
from PIL import Image
from sqlalchemy import func, select

from bench._machine import machine_info
from bench._servers import ProcessGroup, run_server_bench
from services.settings import Settings
from services.store import repo
from services.store.db import session_scope
from services.store.models import Job, Upload
from services.workers import orchestrator
from services.workers.runner import build_runtime
from tests.factories.manifest import make_manifest
from tests.factories.video import make_box_bomb, make_resolution_bomb, make_video, png_bomb_bytes

ROOT = Path(__file__).resolve().parents[1]
WEB_STACK = ("uvicorn", "starlette", "python_multipart", "av", "PIL")
MIB = 1024 * 1024
SAMPLE_INTERVAL_S = 0.01
RSS_TARGET_MIB = 300
BOUNDARY = "benchhostile7d1e0b"
MULTIPART = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
OCTETS = {"Content-Type": "application/octet-stream"}
CHUNK = 64 * 1024


@dataclass(frozen=True)
class BenchConfig:
    """repeats: requests per input (the median time is reported); box_bomb_mib: size of the
    file of empty 8-byte ISO-BMFF boxes; junk_mib: size of the unknown multipart part, sent
    chunked (no Content-Length)."""

    out: Path
    repeats: int = 3
    box_bomb_mib: int = 48
    junk_mib: int = 256
    quick: bool = False


class RssSampler:
    """Peak RSS of one process, and of it plus its children (the bounded probe process), sampled
    every SAMPLE_INTERVAL_S while the `with` block runs."""

    def __init__(self, pid: int) -> None:
        self.process = psutil.Process(pid)
        self.peak_mib = self.peak_with_children_mib = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _sample(self) -> None:
        own = self.process.memory_info().rss
        total = own
        for child in self.process.children(recursive=True):
            with contextlib.suppress(psutil.Error):  # a probe child that just exited
                total += child.memory_info().rss
        self.peak_mib = max(self.peak_mib, own / MIB)
        self.peak_with_children_mib = max(self.peak_with_children_mib, total / MIB)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._sample()
            time.sleep(SAMPLE_INTERVAL_S)

    def __enter__(self) -> RssSampler:
        self._sample()
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()


# --- the inputs -----------------------------------------------------------------------------


def _part(name: str, data: bytes, filename: str | None = None) -> bytes:
    disposition = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
    return f"--{BOUNDARY}\r\nContent-Disposition: {disposition}\r\n\r\n".encode() + data + b"\r\n"


def _job_body(video: bytes, manifest: dict | str, *extra: bytes) -> bytes:
    text = manifest if isinstance(manifest, str) else json.dumps(manifest)
    return (
        _part("video", video, "capture.mp4")
        + _part("manifest", text.encode())
        + b"".join(extra)
        + f"--{BOUNDARY}--\r\n".encode()
    )


@dataclass
class Request:
    """One input: the route, its body (bytes, or a factory of the bytes or of a generator for
    a chunked body, called per request) and the status expected."""

    name: str
    what: str
    path: str
    headers: dict[str, str]
    body: bytes | Callable[[], bytes | Iterator[bytes]]
    expect: int


def build_inputs(work: Path, config: BenchConfig) -> tuple[list[Request], list[Request]]:
    """(baselines, hostile inputs)."""
    small = make_video(work / "small.mp4", frames=30, size=(320, 240)).read_bytes()
    manifest = make_manifest(until="ingest")
    nan = make_manifest(until="ingest")
    nan["cameras"]["fixed"]["extrinsics"]["orientation_wxyz"] = [float("nan"), 0.0, 0.0, 0.0]
    inf = make_manifest(until="ingest")
    inf["human_time"]["calibration_s"] = float("inf")
    path_asset = make_manifest(until="ingest")
    path_asset["objects"][1]["asset"] = "/etc/ssl/certs/../../../root/secret.obj"
    cost_bomb = make_manifest(
        target_demos=1_000_000, source_demos=10_000, augment_trials_per_shard=1
    )
    box_bomb = make_box_bomb(
        work / "boxes.mp4", boxes=(config.box_bomb_mib * MIB - 24) // 8
    ).read_bytes()
    resolution_bomb = make_resolution_bomb(work / "huge.avi").read_bytes()
    png_bomb = png_bomb_bytes((100_000, 100_000))
    junk_head = _job_body(small, manifest)[: -len(f"--{BOUNDARY}--\r\n")]
    junk_head += f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="junk"\r\n\r\n'.encode()

    def junk() -> Iterator[bytes]:  # generated: never in memory in full
        yield junk_head
        block = b"x" * CHUNK
        for _ in range(config.junk_mib * MIB // CHUNK):
            yield block
        yield f"\r\n--{BOUNDARY}--\r\n".encode()

    header_head = f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="video"; filename="'

    def header_bomb() -> Iterator[bytes]:
        yield header_head.encode()
        block = b"a" * CHUNK
        for _ in range(64 * MIB // CHUNK):
            yield block

    serial = itertools.count()

    def fresh_small() -> bytes:  # new bytes per repeat (a trailing 'free' box): never a dedup
        return small + struct.pack(">I4sQ", 16, b"free", next(serial))

    jobs = "/v1/jobs"
    baselines = [
        Request("upload_small_video", f"POST /v1/uploads, {len(small)} B 320x240 MP4",
                "/v1/uploads?filename=small.mp4", OCTETS, fresh_small, 201),
        Request("job_small_video", "POST /v1/jobs, the same video + the demo manifest "
                "(until ingest)", jobs, MULTIPART, _job_body(small, manifest), 202),
    ]
    hostile = [
        Request("cost_bomb", "manifest: target_demos 1e6, source_demos 1e4, "
                "augment_trials_per_shard 1", jobs, MULTIPART, _job_body(small, cost_bomb), 422),
        Request("nan_quaternion", "manifest: NaN in a camera quaternion", jobs, MULTIPART,
                _job_body(small, json.dumps(nan)), 422),
        Request("infinite_number", "manifest: Infinity calibration_s", jobs, MULTIPART,
                _job_body(small, json.dumps(inf)), 422),
        Request("path_asset", "manifest: objects[1].asset names a file path", jobs, MULTIPART,
                _job_body(small, path_asset), 422),
        Request("resolution_bomb", f"{len(resolution_bomb)} B AVI declaring 16000x16000",
                "/v1/uploads?filename=huge.avi", OCTETS, resolution_bomb, 422),
        Request("box_bomb", f"{len(box_bomb) / MIB:.0f} MiB of empty 8-byte ISO-BMFF boxes",
                "/v1/uploads?filename=boxes.mp4", OCTETS, box_bomb, 422),
        Request("png_bomb", f"{len(png_bomb)} B PNG declaring 100000x100000",
                "/v1/uploads?filename=bomb.png", OCTETS, png_bomb, 422),
        Request("junk_part", f"chunked job body with a {config.junk_mib} MiB unknown 'junk' "
                "part", jobs, MULTIPART, junk, 422),
        Request("part_header_bomb", "a 64 MiB multipart part header, chunked", jobs, MULTIPART,
                header_bomb, 413),
    ]  # fmt: skip
    return baselines, hostile


# --- the measurement -----------------------------------------------------------------------


@dataclass
class Answer:
    status: int | None
    body: bytes
    answer_s: float | None  # request start -> the response's first byte
    complete_s: float  # request start -> the whole response read (or the connection closed)
    sent_bytes: int


def post_raw(url: str, path: str, headers: dict[str, str], body) -> Answer:
    """POST over a plain socket, sending from a thread while the response is read, so a server
    that answers before the body is in is timed when it answers (httpx sends the whole body
    first). A bytes body goes with Content-Length, a generator chunked."""
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=120)
    chunked = not isinstance(body, bytes)
    head = [f"POST {path} HTTP/1.1", f"Host: {host}:{port}", "Connection: close"]
    head += [f"{k}: {v}" for k, v in headers.items()]
    head.append("Transfer-Encoding: chunked" if chunked else f"Content-Length: {len(body)}")
    sent = [0]

    def send() -> None:
        try:
            sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode())
            for chunk in body if chunked else (body[i : i + CHUNK] for i in range(0, len(body),
                                                                                CHUNK)):
                sock.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk) if chunked else chunk)
                sent[0] += len(chunk)
            if chunked:
                sock.sendall(b"0\r\n\r\n")
        except OSError:  # the server answered and closed before the body was in
            pass

    t0 = time.perf_counter()
    sender = threading.Thread(target=send, daemon=True)
    sender.start()
    data, first = b"", None
    while True:
        try:
            chunk = sock.recv(65536)
        except OSError:
            break
        if not chunk:
            break
        first = first if first is not None else time.perf_counter() - t0
        data += chunk
        if b"\r\n\r\n" in data:
            header, _, rest = data.partition(b"\r\n\r\n")
            length = next((int(line.split(b":", 1)[1]) for line in header.split(b"\r\n")
                           if line.lower().startswith(b"content-length:")), None)
            if length is not None and len(rest) >= length:
                break
    complete = time.perf_counter() - t0
    sock.close()
    sender.join(timeout=30)
    header, _, rest = data.partition(b"\r\n\r\n")
    status = int(header.split(b" ", 2)[1]) if header.startswith(b"HTTP/") else None
    return Answer(status, rest, first, complete, sent[0])


def send_once(url: str, key: str, request: Request, api_pid: int) -> dict:
    body = request.body() if callable(request.body) else request.body
    headers = {**request.headers, "Authorization": f"Bearer {key}"}
    with RssSampler(api_pid) as rss:
        answer = post_raw(url, request.path, headers, body)
    try:
        payload = json.loads(answer.body)
    except ValueError:
        payload = {"detail": answer.body[:240].decode(errors="replace")}
    detail = str(payload.get("detail", ""))[:240] if isinstance(payload, dict) else ""
    job_id = payload.get("id") if answer.status == 202 else None
    return {"status": answer.status, "detail": detail, "seconds": answer.answer_s,
            "complete_s": answer.complete_s, "sent_mib": answer.sent_bytes / MIB,
            "job_id": job_id, "rss_peak_mib": rss.peak_mib,
            "rss_peak_with_children_mib": rss.peak_with_children_mib}


def measure(url: str, key: str, request: Request, api_pid: int, repeats: int) -> dict:
    runs = [send_once(url, key, request, api_pid) for _ in range(repeats)]
    times = [r["seconds"] if r["seconds"] is not None else r["complete_s"] for r in runs]
    return {
        "what": request.what,
        "expected_status": request.expect,
        "statuses": [r["status"] for r in runs],
        "as_expected": all(r["status"] == request.expect for r in runs),
        "detail": runs[0]["detail"],
        "seconds_median": round(statistics.median(times), 4),
        "seconds_max": round(max(times), 4),
        "complete_s_median": round(statistics.median(r["complete_s"] for r in runs), 4),
        "sent_mib_max": round(max(r["sent_mib"] for r in runs), 1),
        "rss_peak_mib": round(max(r["rss_peak_mib"] for r in runs), 1),
        "rss_peak_with_children_mib": round(max(r["rss_peak_with_children_mib"] for r in runs), 1),
        "job_ids": [r["job_id"] for r in runs if r["job_id"]],
    }


def _stored(rt, tenant_id: str) -> dict:
    with rt.session() as s:
        jobs = s.scalar(select(func.count()).select_from(Job).where(Job.tenant_id == tenant_id))
        uploads = s.scalar(
            select(func.count()).select_from(Upload).where(Upload.tenant_id == tenant_id)
        )
    return {"jobs": jobs, "uploads": uploads,
            "objects": len(rt.store.list(f"uploads/{tenant_id}/"))}


def _new_tenant(settings, label: str) -> tuple[str, str]:
    with session_scope(settings.database_url) as s:
        tenant = repo.create_tenant(s, name=f"bench-{label}-{os.getpid()}-{time.time_ns()}")
        _, key = repo.create_api_key(s, tenant_id=tenant.id, label="bench")
        return tenant.id, key


def run(config: BenchConfig) -> dict:
    settings = Settings()
    rt = build_runtime(settings)
    rt.store.ensure_ready()
    _, base_key = _new_tenant(settings, "baseline")
    hostile_tenant, hostile_key = _new_tenant(settings, "hostile")
    results: dict = {
        "benchmark": "hostile",
        "timestamp": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {**machine_info(WEB_STACK), "hostname": socket.gethostname()},
        "config": {**asdict(config), "out": str(config.out)},
        "rss_target_mib": RSS_TARGET_MIB,
        "notes": [
            "seconds_*: POST start to the response's first byte (time to the 4xx), median of "
            "`repeats`; the client sends from a thread over a plain socket while it reads, so "
            "an early answer is timed when it comes. complete_s_median: until the response "
            "was read; sent_mib_max: how much of the body the client got to send. Client and "
            "server share this machine's CPUs.",
            "RSS: the API process (dream serve, one uvicorn worker) sampled every 10 ms "
            "during the request; *_with_children adds its child processes (the video probe "
            "runs in a child with an address-space limit). idle_rss_mib: after a warm-up "
            "upload, before the first measured request.",
            "Baselines (a normal small upload and a normal job submission) run first on the "
            "same fresh API process and tenant limits; hostile inputs come from a second "
            "tenant whose stored jobs/uploads/objects are counted afterwards (expected 0).",
            "Bodies are prepared before timing; the junk part and the header bomb are "
            "generated while sending (Transfer-Encoding: chunked).",
        ],
    }
    work = Path(tempfile.mkdtemp(prefix="dream-bench-hostile-"))
    group = ProcessGroup(work)
    job_ids: list[str] = []
    try:
        baselines, hostile = build_inputs(work, config)
        api, url = group.start_api("api")
        pid = api.process.pid
        warm = httpx.post(url + "/v1/uploads?filename=warm.png", content=_tiny_png(),
                          headers={**OCTETS, "Authorization": f"Bearer {base_key}"}, timeout=60)
        if warm.status_code != 201:
            raise RuntimeError(f"warm-up upload answered {warm.status_code}: {warm.text[:300]}")
        results["idle_rss_mib"] = round(psutil.Process(pid).memory_info().rss / MIB, 1)
        results["baseline"] = {}
        for request in baselines:
            block = measure(url, base_key, request, pid, config.repeats)
            job_ids += block.pop("job_ids")
            results["baseline"][request.name] = block
            print(f"baseline {request.name}: {block['statuses']} "
                  f"{block['seconds_median']:.3f} s", flush=True)
        results["hostile"] = {}
        for request in hostile:
            block = measure(url, hostile_key, request, pid, config.repeats)
            job_ids += block.pop("job_ids")
            results["hostile"][request.name] = block
            print(f"{request.name}: {block['statuses']} {block['seconds_median']:.3f} s",
                  flush=True)
        results["hostile_stored"] = _stored(rt, hostile_tenant)
        peak = max(b["rss_peak_mib"] for b in results["hostile"].values())
        results["summary"] = {
            "all_hostile_answered_as_expected": all(
                b["as_expected"] for b in results["hostile"].values()),
            "hostile_rss_peak_mib": peak,
            "hostile_rss_peak_with_children_mib": max(
                b["rss_peak_with_children_mib"] for b in results["hostile"].values()),
            "rss_under_target": peak < RSS_TARGET_MIB,
            "slowest_hostile": max(results["hostile"],
                                   key=lambda n: results["hostile"][n]["seconds_median"]),
            "nothing_stored": results["hostile_stored"] == {"jobs": 0, "uploads": 0,
                                                              "objects": 0},
        }  # fmt: skip
        results["api_log_tail"] = api.tail(2000)
    finally:
        group.stop_all()
        _cancel(rt, job_ids)
    results["logs_dir"] = str(work)
    return results


def _tiny_png() -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), (10, 20, 30)).save(buf, format="PNG")
    return buf.getvalue()


def _cancel(rt, job_ids: list[str]) -> None:
    """The baseline jobs need not run: cancelled (best effort, the servers are throw-away)."""
    for job_id in job_ids:
        try:
            with rt.session() as s:
                job = s.get(Job, job_id)
                if job is not None:
                    orchestrator.cancel_job(s, job=job)
        except Exception as exc:  # cleanup must not hide the results
            print(f"cancel of job {job_id} failed: {exc}", file=sys.stderr)


def print_table(r: dict) -> None:
    m = r["machine"]
    print(f"machine: {m['cpu_count']} CPUs, Python {m['python']}, {r['timestamp']}; "
          f"API idle RSS {r['idle_rss_mib']} MiB")
    rows = [("input", "status", "to answer s", "max s", "sent MiB", "RSS peak MiB",
             "+children MiB")]
    for section in ("baseline", "hostile"):
        for name, b in r[section].items():
            label = f"{'(baseline) ' if section == 'baseline' else ''}{name}"
            status = ",".join(str(s) for s in b["statuses"]) + ("" if b["as_expected"] else " !")
            rows.append((label, status, f"{b['seconds_median']:.3f}", f"{b['seconds_max']:.3f}",
                         f"{b['sent_mib_max']:.1f}", f"{b['rss_peak_mib']:.0f}",
                         f"{b['rss_peak_with_children_mib']:.0f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
    s = r["summary"]
    print(f"hostile: all as expected {s['all_hostile_answered_as_expected']}, RSS peak "
          f"{s['hostile_rss_peak_mib']} MiB (target < {r['rss_target_mib']}: "
          f"{'met' if s['rss_under_target'] else 'MISSED'}), stored {r['hostile_stored']}")


def parse_args(argv: list[str] | None = None) -> BenchConfig:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "hostile.json")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--box-bomb-mib", type=int, default=48)
    parser.add_argument("--junk-mib", type=int, default=256)
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 1 repeat, 8 MiB box bomb, 16 MiB junk part")
    args = parser.parse_args(argv)
    if args.quick:
        return BenchConfig(args.out, repeats=1, box_bomb_mib=8, junk_mib=16, quick=True)
    return BenchConfig(args.out, args.repeats, args.box_bomb_mib, args.junk_mib)


def main(argv: list[str] | None = None) -> int:
    return run_server_bench("hostile", parse_args(argv), run, print_table)


if __name__ == "__main__":
    sys.exit(main())
