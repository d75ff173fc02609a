"""The process supervisor of `lightdome up`, with small real child processes."""

from __future__ import annotations

import io
import sys
import threading

from lightdome.stack.supervisor import ProcessSpec, Supervisor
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
