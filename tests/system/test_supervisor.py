"""The one process supervisor (`lightdome up`, `lightdome capture`), with small real child processes."""

from __future__ import annotations

import io
import sys
import threading

import pytest

from lightdome.stack.commands import free_port
from lightdome.stack.supervisor import ProcessExited, ProcessSpec, StartupError, Supervisor
from tests.conftest import wait_for
from tests.system.conftest import pid_alive

# a child that records SIGTERM in a file, then exits
CHILD = """
import signal, sys, time
def bye(*_):
    open(sys.argv[1], "a").write(sys.argv[2] + "\\n"); sys.exit(0)
signal.signal(signal.SIGTERM, bye)
print("hello from", sys.argv[2], flush=True)
while True: time.sleep(0.1)
"""


def spec(name: str, tmp, wave: int = 0, code: str = CHILD) -> ProcessSpec:
    return ProcessSpec(name, [sys.executable, "-c", code, str(tmp / "stopped"), name], wave=wave)


def run_in_thread(sup: Supervisor):
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("code", sup.run()), daemon=True)
    t.start()
    return t, result


def test_stops_children_in_reverse_order_and_relays_output(tmp_path):
    out = io.StringIO()
    sup = Supervisor([spec("a", tmp_path), spec("b", tmp_path, wave=1), spec("c", tmp_path, wave=1)], out=out)
    t, result = run_in_thread(sup)
    # every child has said hello, i.e. installed its SIGTERM handler (a child still starting up when the stop
    # comes dies of the signal's default action without recording it: this raced under load)
    wait_for(lambda: len(sup.procs) == 3 and all(f"hello from {n}" in out.getvalue() for n in "abc"), 30,
             what="three children")
    pids = [p.pid for _, p in sup.procs]
    sup.request_stop()
    t.join(30)
    assert result["code"] == 0
    assert (tmp_path / "stopped").read_text().split() == ["c", "b", "a"]
    assert not any(pid_alive(p) for p in pids)
    assert "[a] hello from a" in out.getvalue() and "[up] all processes stopped" in out.getvalue()


def test_a_crashed_child_is_restarted_then_given_up_on(tmp_path):
    out = io.StringIO()
    crash = "import sys; print('crash', flush=True); sys.exit(3)"
    sup = Supervisor([spec("ok", tmp_path), spec("bad", tmp_path, wave=1, code=crash)], out=out,
                     max_restarts=2, restart_window_s=60)
    t, result = run_in_thread(sup)
    t.join(60)
    assert result["code"] == 1
    text = out.getvalue()
    assert text.count("bad exited with status 3; restarting it") == 2
    assert "times in 60 s; stopping everything" in text
    assert (tmp_path / "stopped").read_text().split() == ["ok"]  # the healthy one was stopped cleanly


def test_failed_start_stops_what_was_started(tmp_path):
    out = io.StringIO()
    sup = Supervisor([spec("first", tmp_path),
                      ProcessSpec("never", [sys.executable, "-c", "import sys; sys.exit(2)"],
                                  health_url="http://127.0.0.1:9/healthz", wave=1)], out=out)
    assert sup.run() == 1
    assert "start-up failed: never exited with status 2 while starting" in out.getvalue()
    assert (tmp_path / "stopped").read_text().split() == ["first"]


def test_a_child_that_ignores_sigterm_is_killed(tmp_path):
    stubborn = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('up', flush=True)\n" \
               "while True: time.sleep(0.1)"
    out = io.StringIO()
    sup = Supervisor([ProcessSpec("stubborn", [sys.executable, "-c", stubborn])], out=out, grace_s=1.0)
    t, result = run_in_thread(sup)
    wait_for(lambda: "[stubborn] up" in out.getvalue(), 30, what="the child")
    pid = sup.procs[0][1].pid
    sup.request_stop()
    t.join(30)
    assert result["code"] == 0
    assert not pid_alive(pid)
    assert "did not stop in 1 s; killing it" in out.getvalue()


def test_one_by_one_with_log_files_ready_checks_and_a_clear_failure(tmp_path):
    """The way `lightdome capture` uses it: launch() waits for each to be ready, each child logs to its
    own file, and a child that dies (while starting, or later: check()) fails with the end of its log."""
    out = io.StringIO()
    flag = tmp_path / "ready-flag"
    writes_flag = f"import pathlib, time; print('making the flag', flush=True); time.sleep(0.3); " \
                  f"pathlib.Path({str(flag)!r}).touch()\nwhile True: time.sleep(0.1)"
    with Supervisor(out=out, log_dir=tmp_path, label="capture", grace_s=5) as sup:
        proc = sup.launch(ProcessSpec("flagger", [sys.executable, "-c", writes_flag], ready_files=(str(flag),),
                                      ready=lambda: flag.stat().st_size == 0))
        assert flag.exists() and proc.poll() is None
        sup.launch(spec("worker", tmp_path))
        sup.check()  # all alive
        with pytest.raises(StartupError) as failed:
            sup.launch(ProcessSpec("broken", [sys.executable, "-c",
                                              "import sys; print('no such scene', flush=True); sys.exit(2)"],
                                   health_url="http://127.0.0.1:9/healthz"))
        assert "broken exited with status 2 while starting" in str(failed.value)
        assert "no such scene" in str(failed.value) and str(tmp_path / "broken.log") in str(failed.value)
        proc.kill()
        proc.wait()
        with pytest.raises(ProcessExited, match="flagger exited with status -9"):
            sup.check()
        pids = [p.pid for _, p in sup.procs]
    assert not any(pid_alive(p) for p in pids)
    assert (tmp_path / "flagger.log").read_text() == "making the flag\n"  # its own file, nothing relayed
    assert "[flagger]" not in out.getvalue() and "[capture] flagger is ready" in out.getvalue()
    assert (tmp_path / "stopped").read_text().split() == ["worker"]


def test_health_that_says_not_ok_is_not_ready_when_required(tmp_path):
    """A service that answers 200 with {"ok": false} (the rig before its bus is up) is ready for
    `lightdome up` (which only needs it to answer), but not where require_ok says so (the capture)."""
    port = free_port()
    server = f"""
import http.server, json
class H(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        body = json.dumps({{"ok": False}}).encode()
        self.send_response(200); self.send_header("Content-Length", str(len(body))); self.end_headers()
        self.wfile.write(body)
    def log_message(self, *a): pass
http.server.HTTPServer(("127.0.0.1", {port}), H).serve_forever()
"""
    url = f"http://127.0.0.1:{port}/healthz"
    with Supervisor(out=io.StringIO()) as sup:
        sup.launch(ProcessSpec("lenient", [sys.executable, "-c", server], health_url=url))
        strict = ProcessSpec("strict", ["true"], health_url=url, require_ok=True)
        assert not sup.is_ready(strict)
        assert sup.is_ready(ProcessSpec("lenient", ["true"], health_url=url))
