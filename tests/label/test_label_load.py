"""Load and fault: 20 annotators label over HTTP while the server is SIGKILLed once and restarted.

Every label a client saw acknowledged must be in the database exactly once afterwards; clients
retry unacknowledged requests with the same request id (as the page's JavaScript does).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from label_helpers import fresh_db_url

pytestmark = pytest.mark.slow

N_ANNOTATORS = 20
LABELS_EACH = 100
DEADLINE_S = 240.0
CHOICES = ("left", "right", "equal", "skip")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(args: list[str], log: Path) -> subprocess.Popen:
    out = open(log, "ab")  # noqa: SIM115  (closed with the process)
    return subprocess.Popen([sys.executable, "-c", "from ptrl.cli import main; main()", "serve", *args],
                            stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})


def wait_healthy(base: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    import httpx

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, "server exited during start-up"
        try:
            if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError("server did not become healthy")


@pytest.mark.slow
def test_acknowledged_labels_survive_sigkill_exactly_once(tmp_path: Path, datasets_dir: Path):
    import httpx
    from sqlalchemy import func, select

    from ptrl.data import load_d4rl_hdf5, sample_queries
    from ptrl.label import store
    from ptrl.label.db import Database
    from ptrl.label.schema import Label

    src = datasets_dir / "hopper-v5-sac-medium-replay.hdf5"
    ds = load_d4rl_hdf5(src)
    sample_queries(ds, LABELS_EACH, segment_length=20, rng=np.random.default_rng(1)).save(tmp_path / "q.npz")
    url = fresh_db_url(tmp_path)  # SQLite, or $PTRL_TEST_DB_URL
    db = Database(url)
    tokens = [store.add_annotator(db, f"a{i:02d}")[1] for i in range(N_ANNOTATORS)]
    db.dispose()
    (tmp_path / "clips").mkdir()
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    args = ["--dataset", str(src), "--queries", str(tmp_path / "q.npz"), "--prefs-out", str(tmp_path / "prefs.npz"),
            "--db", url, "--k", str(N_ANNOTATORS), "--port", str(port), "--videos-from", str(tmp_path / "clips")]
    log = tmp_path / "server.log"
    proc = start_server(args, log)
    procs = [proc]
    try:
        wait_healthy(base, proc)
        acked: list[dict[int, str]] = [dict() for _ in range(N_ANNOTATORS)]
        retries = [0] * N_ANNOTATORS
        failures: list[str] = []
        total = [0]
        lock = threading.Lock()
        end = time.monotonic() + DEADLINE_S

        def request(c: httpx.Client, i: int, method: str, path: str, body: dict | None = None) -> dict:
            wait = 0.05
            while time.monotonic() < end:
                try:
                    r = c.request(method, path, json=body)
                    if r.status_code < 500:
                        assert r.status_code == 200, r.text
                        return r.json()
                except (httpx.TransportError, httpx.TimeoutException):
                    pass
                retries[i] += 1
                time.sleep(wait)
                wait = min(wait * 2, 1.0)
            raise TimeoutError(f"{method} {path} never acknowledged")

        def annotator(i: int) -> None:
            rng = np.random.default_rng(100 + i)
            rids: dict[int, str] = {}
            headers = {"Authorization": f"Bearer {tokens[i]}"}
            try:
                with httpx.Client(base_url=base, headers=headers, timeout=10.0) as c:
                    while len(acked[i]) < LABELS_EACH:
                        nxt = request(c, i, "GET", "/api/next")
                        assert nxt["query"] is not None, f"a{i:02d}: queue empty after {len(acked[i])} labels"
                        for qid in [nxt["query"]["id"], *nxt["queued"]]:
                            if qid in acked[i]:
                                continue
                            choice = CHOICES[int(rng.integers(4))]
                            rid = rids.setdefault(qid, f"a{i:02d}-q{qid}-" + os.urandom(6).hex())
                            ack = request(c, i, "POST", "/api/labels",
                                          {"query_id": qid, "choice": choice, "request_id": rid})
                            assert ack["label"]["query_id"] == qid and ack["label"]["choice"] == choice
                            acked[i][qid] = choice
                            with lock:
                                total[0] += 1
            except BaseException as exc:  # noqa: BLE001  (reported by the main thread)
                failures.append(f"a{i:02d}: {exc!r}")

        threads = [threading.Thread(target=annotator, args=(i,), daemon=True) for i in range(N_ANNOTATORS)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        while total[0] < N_ANNOTATORS * LABELS_EACH // 3 and time.monotonic() < end and not failures:
            time.sleep(0.05)
        acked_at_kill = total[0]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        proc = start_server(args, log)
        procs.append(proc)
        wait_healthy(base, proc)
        for t in threads:
            t.join(timeout=max(1.0, end - time.monotonic()))
        elapsed = time.monotonic() - t0
        assert not failures, failures[:3]
        assert all(not t.is_alive() for t in threads), "clients still running at the deadline"
        assert 0 < acked_at_kill < N_ANNOTATORS * LABELS_EACH, "the kill did not happen under load"
        assert sum(retries) > 0, "no request was interrupted by the kill"
        print(f"\n{N_ANNOTATORS * LABELS_EACH} labels in {elapsed:.1f} s; killed after {acked_at_kill}; "
              f"{sum(retries)} retries; load {open('/proc/loadavg').read().split()[:3]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
    db = Database(url)
    with db.session() as s:
        from ptrl.label.schema import Annotator

        names = {a.id: a.name for a in s.scalars(select(Annotator))}
        rows = s.execute(select(Label.annotator_id, Label.query_id, Label.value)).all()
        dup = s.execute(select(Label.annotator_id, Label.query_id, func.count()).group_by(
            Label.annotator_id, Label.query_id).having(func.count() > 1)).all()
    assert dup == []
    stored: dict[str, dict[int, float]] = {}
    for aid, qid, value in rows:
        stored.setdefault(names[aid], {})[qid] = value
    for i in range(N_ANNOTATORS):
        want = {qid: store.CHOICES[c] for qid, c in acked[i].items()}
        assert stored.get(f"a{i:02d}") == want  # every acknowledged label, exactly once, nothing else
    assert len(rows) == N_ANNOTATORS * LABELS_EACH
    # the graceful stop wrote the export with every label
    from ptrl.data.preferences import PreferenceSet

    assert len(PreferenceSet.load(tmp_path / "prefs.npz")) == N_ANNOTATORS * LABELS_EACH
