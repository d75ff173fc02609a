"""Benchmark (not a test): the security and robustness probes, re-run against a real ``lightdome up``.

    .venv/bin/python bench/bench_hostile.py [--redis redis://127.0.0.1:6379/0] [--mib 300] [--examples 10]
        [--skip routes,memory,data,fuzz,loss] [--keep DIR]

Starts ``lightdome up`` (simulated dome, scene ``can`` at 64×48, time scale 0) in a temporary data
directory on free ports with a Redis key prefix of its own; the token is the fresh one ``lightdome up``
makes and prints. Once it is up: a capture (``tiny-8``) and a small job give one finished object. Then:

1. routes: every operation of each service's ``/openapi.json`` that is not GET/HEAD/OPTIONS, sent without a
   token (body ``{}``, path parameters ``probe``), directly and through the gateway's ``/api/<service>``:
   each answer that is not 401/403 is an open acting route. The GETs (real names filled in) are timed:
   the slowest open ones are listed.
2. memory: a chunked ``POST /v1/jobs`` of --mib MiB streamed to the job API and to the gateway
   (``/api/jobs/v1/jobs``), without the token and with it: status, bytes sent before the answer came, and
   VmRSS / VmHWM of the service's process (``[up] NAME has pid N``) before and after.
3. data: the data-loss cases (an existing object without ``replace``, ``out`` on a capture, outside the
   data folder or relative, ``/api/process`` without the token, a cross-origin ``text/plain`` POST, a BTF
   store with a garbage ``zarr.json`` in the render service's listing).
4. fuzz: the schemathesis harness of ``tests/fuzz`` (``harness._fuzz_operation``) against each running
   service's OpenAPI with the token, --examples per operation: 5xx answers and schema findings per service.
   It runs last on the stack, as it jogs, deletes and injects faults.
5. loss: after the stack is stopped, one run of ``bench_worker_loss.one_run``: seconds from the SIGKILL
   of a worker's main process until its task is held by another worker again.

Every process it starts is stopped (``lightdome up`` with SIGINT, anything left with SIGKILL to its
process group) and the prefix's Redis keys are deleted.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parents[1]
SERVICES = ("rig", "jobs", "render", "web", "dome")
PROXIED = ("rig", "jobs", "render")  # the gateway forwards /api/<name>/... to these
TINY = {"n_patches": 16, "block_size": 8, "voxel_resolution": 32, "patch_size": 6}
STREAMING = {("rig", "GET /v1/events"), ("jobs", "GET /v1/jobs/{job_id}/events")}
MIB = 1 << 20


def wait(cond, timeout: float, what: str, interval: float = 0.1):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = cond()
        if value:
            return value
        time.sleep(interval)
    raise SystemExit(f"timed out after {timeout}s waiting for {what}")


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except (OSError, IndexError):
        return False


def mem(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM of a process, MiB."""
    text = Path(f"/proc/{pid}/status").read_text()
    return {k: int(re.search(rf"^{k}:\s+(\d+) kB", text, re.M).group(1)) / 1024 for k in ("VmRSS", "VmHWM")}


class Stack:
    """One ``lightdome up`` in ``data``, as a user starts it (its own session), on free ports."""

    def __init__(self, data: Path, redis_url: str, prefix: str):
        from lightdome.stack import commands
        from lightdome.stack.commands import StackOptions

        self.data, self.redis_url, self.prefix = data, redis_url, prefix
        port = commands.free_stack_port()
        self.ports = StackOptions.ports(port)
        self.url = {name: f"http://127.0.0.1:{p}" for name, p in self.ports.items()}
        data.mkdir(parents=True, exist_ok=True)
        self.log = data / "up.log"
        argv = commands.argv(commands.up(data_dir=data, port=port, scene="can", width=64, height=48,
                                         time_scale=0.0, redis_url=redis_url, prefix=prefix))
        env = {k: v for k, v in os.environ.items() if k != "LIGHTDOME_TOKEN"}  # let `up` make a fresh one
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO / "services"), env.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(argv, stdout=open(self.log, "wb"), stderr=subprocess.STDOUT, cwd=REPO,
                                     start_new_session=True, env=env)
        self.token = ""

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def pids(self) -> dict[str, int]:
        return {n: int(p) for n, p in re.findall(r"^\[up\] (\S+) has pid (\d+)$", self.text(), re.M)}

    def wait_up(self, timeout: float = 240) -> None:
        def ready():
            if self.proc.poll() is not None:
                raise SystemExit(f"lightdome up exited ({self.proc.returncode}):\n{self.text()[-3000:]}")
            return "lightdome is up" in self.text()
        wait(ready, timeout, "lightdome up to print its URLs", interval=0.3)
        self.token = re.search(r"^\[up\]\s+token\s+(\S+)", self.text(), re.M).group(1)
        import httpx

        wait(lambda: httpx.get(self.url["web"] + "/healthz", params={"require": "all"}, timeout=5).status_code
             == 200, 60, "the gateway's /healthz?require=all")

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def stop(self) -> None:
        pids = self.pids()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # Ctrl-C: the supervisor stops its children in reverse order
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        for name, pid in pids.items():  # each child runs in its own process group
            if _alive(pid):
                print(f"  {name} (pid {pid}) outlived lightdome up: SIGKILL", flush=True)
                try:
                    os.killpg(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        import redis

        r = redis.Redis.from_url(self.redis_url)
        keys = list(r.scan_iter(f"{self.prefix}*"))
        if keys:
            r.delete(*keys)


# ---- the finished object all probes use --------------------------------------------------------------
def make_object(stack: Stack, session: str = "s1", obj: str = "o1") -> dict:
    """A tiny-8 capture on the simulated dome, processed (TINY params) through the gateway."""
    import httpx

    web = stack.url["web"]
    r = httpx.post(f"{web}/api/rig/v1/sessions", json={"name": session, "plan": "tiny-8"}, headers=stack.auth,
                   timeout=30)
    if r.status_code not in (200, 201):
        raise SystemExit(f"capture refused: {r.status_code} {r.text}")
    s = wait(lambda: (lambda s: s if s["state"] == "finished" else None)(
        httpx.get(f"{web}/api/rig/v1/sessions/{session}", timeout=10).json()), 180, "the capture")
    if s["exit_status"] != "success":
        raise SystemExit(f"capture {session}: {s}")
    r = httpx.post(f"{web}/api/process", json={"session": session, "object": obj, "params": TINY},
                   headers=stack.auth, timeout=60)
    if r.status_code not in (200, 202):
        raise SystemExit(f"/api/process refused: {r.status_code} {r.text}")
    jid = r.json()["id"]
    job = wait(lambda: (lambda j: j if j["state"] in ("succeeded", "failed", "cancelled") else None)(
        httpx.get(f"{stack.url['jobs']}/v1/jobs/{jid}", timeout=10).json()), 300, "the job", interval=0.3)
    if job["state"] != "succeeded":
        raise SystemExit(f"job {jid}: {job}")
    return {"session": session, "object": obj, "job": jid, "capture": s["store"], "request": job["request"]}


# ---- 1. routes ---------------------------------------------------------------------------------------
def _operations(base: str):
    import httpx

    doc = httpx.get(f"{base}/openapi.json", timeout=10).json()
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            if method.lower() in ("get", "head", "options", "post", "put", "patch", "delete"):
                yield method.upper(), path, op


def _fill(path: str, op: dict, values: dict[str, str]) -> str:
    def one(m):
        name = m.group(1)
        return values.get(name, values.get("*", "probe"))
    return re.sub(r"\{(\w+)\}", one, path)


def probe_routes(stack: Stack, known: dict) -> dict:
    import httpx

    acting, open_acting, gets = [], [], []
    get_values = {"object_id": known["object"], "job_id": known["job"], "index": "0"}
    with httpx.Client(timeout=30) as c:
        for svc in SERVICES:
            base = stack.url[svc]
            for method, path, op in _operations(base):
                if method in ("GET", "HEAD", "OPTIONS"):
                    if (svc, f"{method} {path}") in STREAMING:
                        continue
                    names = [known["session"]]
                    if path.startswith("/v1/plans/"):  # every built-in plan: an estimate is computed once each
                        names = list(c.get(f"{base}/v1/plans").json())
                    for name in names:
                        url = base + _fill(path, op, {**get_values, "name": name})
                        t0 = time.perf_counter()
                        r = c.get(url)
                        label = f"GET {path}"
                        if len(names) > 1:  # and again: a cached answer is cheap the second time
                            t1 = time.perf_counter()
                            c.get(url)
                            label += f" ({name}; again {time.perf_counter() - t1:.3f} s)"
                        gets.append((time.perf_counter() - t0, svc, label, r.status_code, len(r.content)))
                    continue
                body = {"json": {}} if op.get("requestBody") else {}
                targets = [(svc, base + _fill(path, op, {"index": "0"}))]
                if svc in PROXIED:
                    targets.append((f"web→{svc}", stack.url["web"] + f"/api/{svc}" + _fill(path, op, {"index": "0"})))
                for where, url in targets:
                    r = c.request(method, url, **body)
                    acting.append((where, f"{method} {path}", r.status_code))
                    if r.status_code not in (401, 403):
                        open_acting.append((where, f"{method} {path}", r.status_code, r.text[:120]))
    gets.sort(reverse=True)
    return {"acting": acting, "open": open_acting, "gets": gets}


# ---- 2. memory ---------------------------------------------------------------------------------------
def chunked_post(port: int, path: str, total: int, token: str | None, chunk: int = 1 << 16,
                 timeout: float = 120) -> dict:
    """Stream ``total`` bytes as a chunked POST from a generator-like loop over a raw socket, reading the
    answer as soon as one comes. Returns status, bytes of body sent before the answer, seconds."""
    head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f"Transfer-Encoding: chunked\r\n" + (f"Authorization: Bearer {token}\r\n" if token else "")
            + "\r\n").encode()
    payload = (b'{"capture": "' + b"a" * chunk)[:chunk]
    frame = f"{chunk:x}\r\n".encode() + payload + b"\r\n"
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(head)
    s.setblocking(False)
    sent, answer, pending, t0, error = 0, b"", memoryview(b""), time.monotonic(), None
    done_sending = False
    try:
        while True:
            if time.monotonic() - t0 > timeout:
                error = "no answer in time"
                break
            r, w, _ = select.select([s], [] if done_sending else [s], [], 1.0)
            if r:
                data = s.recv(1 << 16)
                if not data:
                    break
                answer += data
                if b"\r\n\r\n" in answer:
                    break
            if w and not r:
                if not pending:
                    pending = memoryview(frame if sent < total else b"0\r\n\r\n")
                try:
                    n = s.send(pending)
                except (BrokenPipeError, ConnectionResetError) as exc:
                    error, done_sending = type(exc).__name__, True
                    continue
                pending = pending[n:]
                if sent >= total and not pending:
                    done_sending = True
                sent += n  # bytes on the wire (chunk framing included) before the answer came
    finally:
        s.close()
    m = re.match(rb"HTTP/1\.[01] (\d{3})", answer)
    return {"status": int(m.group(1)) if m else None, "sent_mib": sent / MIB, "s": time.monotonic() - t0,
            "error": error, "close": b"connection: close" in answer.lower()}


def probe_memory(stack: Stack, mib: int) -> list[dict]:
    pids = stack.pids()
    rows = []
    cases = [("jobs", stack.ports["jobs"], "/v1/jobs"), ("web", stack.ports["web"], "/api/jobs/v1/jobs")]
    for name, port, path in cases:
        for token in (None, stack.token):
            watched = {n: mem(pids[n]) for n in ("jobs", "web")}
            res = chunked_post(port, path, mib * MIB, token)
            time.sleep(0.5)  # let the process settle before reading its RSS again
            after = {n: mem(pids[n]) for n in ("jobs", "web")}
            rows.append({"to": name, "path": path, "token": bool(token), **res,
                         "rss": {n: (watched[n]["VmRSS"], after[n]["VmRSS"]) for n in watched},
                         "hwm": {n: (watched[n]["VmHWM"], after[n]["VmHWM"]) for n in watched}})
    return rows


# ---- 3. data loss ------------------------------------------------------------------------------------
def _tree(d: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(d)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(d.rglob("*"))
            if p.is_file()}


def probe_data(stack: Stack, known: dict) -> list[tuple[str, str, bool, str]]:
    """(case, expected, ok, what happened) per data-loss case."""
    import httpx

    jobs, web, render = stack.url["jobs"], stack.url["web"], stack.url["render"]
    objects = stack.data / "objects"
    obj_store = objects / f"{known['object']}.zarr"
    cap_store = Path(known["capture"])
    req = known["request"]
    out = []

    def post_job(body, headers=None):
        return httpx.post(f"{jobs}/v1/jobs", json=body, headers=stack.auth if headers is None else headers,
                          timeout=30)

    def settle(r):  # a job that was accepted: let it finish before looking at the stores
        if r.status_code in (200, 201, 202):
            jid = r.json().get("id")
            wait(lambda: httpx.get(f"{jobs}/v1/jobs/{jid}", timeout=10).json()["state"]
                 in ("succeeded", "failed", "cancelled"), 300, f"job {jid}", interval=0.3)

    # (a) an existing finished object, no replace
    before_obj, before_tree = (obj_store / "zarr.json").read_bytes(), _tree(obj_store)
    r = post_job({"capture": req["capture"], "scan": req["scan"], "out": str(obj_store), "params": TINY})
    settle(r)
    g = httpx.post(f"{web}/api/process", json={"session": known["session"], "object": known["object"],
                                                "params": TINY}, headers=stack.auth, timeout=30)
    settle(g)
    same = (obj_store / "zarr.json").read_bytes() == before_obj and _tree(obj_store) == before_tree
    out.append(("a  existing object, no replace", "409, store untouched",
                r.status_code == 409 and g.status_code == 409 and same,
                f"jobs API {r.status_code}, /api/process {g.status_code}; zarr.json and files "
                f"{'unchanged' if same else 'CHANGED'}"))
    # (b) out on a capture store
    before_cap = _tree(cap_store)
    r = post_job({"capture": req["capture"], "scan": req["scan"], "out": str(cap_store), "params": TINY})
    settle(r)
    r2 = post_job({"capture": req["capture"], "scan": req["scan"], "out": str(cap_store), "replace": True,
                   "params": TINY})
    settle(r2)
    same = _tree(cap_store) == before_cap
    out.append(("b  out = a capture store", "400, capture untouched",
                r.status_code == 400 and r2.status_code == 400 and same,
                f"{r.status_code} (replace: {r2.status_code}); capture {'unchanged' if same else 'CHANGED'}"))
    # (c) outside the data folder, relative, climbing out
    outside = Path(tempfile.mkdtemp(prefix="ld-hostile-outside-"))
    try:
        tries = {"outside": str(outside / "x.zarr"), "relative": "x.zarr",
                 "dot-dot": str(objects / ".." / ".." / (outside.name + "-up.zarr"))}
        codes = {}
        for k, o in tries.items():
            r = post_job({"capture": req["capture"], "scan": req["scan"], "out": o, "params": TINY})
            settle(r)
            codes[k] = r.status_code
        written = [p for p in (outside / "x.zarr", REPO / "x.zarr", Path.cwd() / "x.zarr",
                               stack.data.parent / (outside.name + "-up.zarr")) if p.exists()]
    finally:
        import shutil

        shutil.rmtree(outside, ignore_errors=True)
    out.append(("c  out outside / relative / ..", "400 each, nothing written",
                all(v == 400 for v in codes.values()) and not written,
                ", ".join(f"{k} {v}" for k, v in codes.items()) + (f"; WRITTEN {written}" if written else "")))
    # (d) /api/process without the token
    before = _tree(objects)
    r = httpx.post(f"{web}/api/process", json={"session": known["session"], "object": "o-notoken"}, timeout=30)
    settle(r)
    same = _tree(objects) == before
    out.append(("d  /api/process, no token", "401, no file", r.status_code == 401 and same,
                f"{r.status_code}; objects folder {'unchanged' if same else 'CHANGED'}"))
    # (e) cross-origin text/plain (what a foreign page may send without a preflight)
    body = json.dumps({"session": known["session"], "object": "o-xorigin", "replace": True})
    tries = {"web /api/process": f"{web}/api/process", "jobs /v1/jobs": f"{jobs}/v1/jobs",
             "dome trigger": f"{stack.url['dome']}/v1/camera/trigger"}
    codes = {}
    before = _tree(objects)
    for k, u in tries.items():
        for origin in ("http://evil.example", None):
            h = {"Content-Type": "text/plain", **({"Origin": origin} if origin else {})}
            r = httpx.post(u, content=body, headers=h, timeout=30)
            if "dome" not in k:
                settle(r)
            codes[f"{k}{'' if origin else ' (no Origin)'}"] = r.status_code
    # the Origin rule on its own: even a request with the token is refused from a foreign origin
    r = httpx.post(f"{web}/api/process", content=body, timeout=30,
                   headers={"Content-Type": "text/plain", "Origin": "http://evil.example", **stack.auth})
    settle(r)
    codes["web /api/process (token, foreign Origin)"] = r.status_code
    same = _tree(objects) == before
    out.append(("e  cross-origin text/plain POST", "refused (401/403/415), no file",
                all(v in (401, 403, 415) for v in codes.values()) and same,
                ", ".join(f"{k} {v}" for k, v in codes.items()) + ("" if same else "; objects CHANGED")))
    # (f) a BTF store with a garbage zarr.json
    bad = objects / "bad.zarr"
    bad.mkdir()
    (bad / "zarr.json").write_bytes(b"\x00{not json at all" + os.urandom(64))

    def listing():
        r = httpx.get(f"{render}/v1/objects", timeout=30)
        if r.status_code != 200:
            return r
        ids = {o["id"]: o for o in r.json()["objects"]}
        return r if "bad" in ids else None
    try:
        r = wait(listing, 20, "the render service to list bad.zarr", interval=0.5)
    except SystemExit:
        r = httpx.get(f"{render}/v1/objects", timeout=30)
    gw = httpx.get(f"{web}/api/render/v1/objects", timeout=30)
    ids = {o["id"]: o for o in r.json().get("objects", [])} if r.status_code == 200 else {}
    b = ids.get("bad", {})
    ok = (r.status_code == 200 and gw.status_code == 200 and known["object"] in ids
          and b.get("status") == "damaged" and "bad" in str(b.get("reason", "")))
    out.append(("f  garbage zarr.json in objects/", "200, others listed, bad named",
                ok, f"{r.status_code} (gateway {gw.status_code}); listed {sorted(ids)}; bad: "
                    f"status {b.get('status')!r}, reason {str(b.get('reason'))[:90]!r}"))
    return out


# ---- 4. fuzz -----------------------------------------------------------------------------------------
def probe_fuzz(stack: Stack, known: dict, examples: int) -> dict:
    import schemathesis

    sys.path.insert(0, str(REPO))
    from tests.fuzz.harness import SERVER_ERRORS_ALLOWED, Findings, _fuzz_operation
    from tests.fuzz.test_openapi_fuzz import render_requests

    class Counted(Findings):
        answers_failing = 0

        def add(self, operation, what, example):
            self.answers_failing += 1
            super().add(operation, what, example)

    known_by = {"rig": {"name": ["paper-72", known["session"]], "index": ["0", "0"]},
                "render": {"object_id": [known["object"]]}, "dome": {"index": ["0"]},
                "jobs": {"job_id": [known["job"]]}, "web": {"object_id": [known["object"]]}}
    bodies = {"render": {"POST /v1/objects/{object_id}/renders": render_requests()}}
    headers = stack.auth
    results = {}
    # the render service before its DELETE deletes the object the other services name; the rig last (e-stop)
    for svc in ("web", "jobs", "dome", "render", "rig"):
        schema = schemathesis.openapi.from_url(stack.url[svc] + "/openapi.json")
        found, t0 = Counted(), time.perf_counter()
        ops = 0
        for result in schema.get_all_operations():
            op = result.ok()
            label = f"{op.method.upper()} {op.path}"
            if (svc, label) in STREAMING:
                continue
            ops += 1
            _fuzz_operation(op, label, found, headers, examples, known_by.get(svc, {}),
                            bodies.get(svc, {}).get(label))
        five = sum(n for c, n in found.statuses.items() if c >= 500)
        bad5 = sum(n for c, n in found.statuses.items() if c >= 500 and c not in SERVER_ERRORS_ALLOWED)
        raised = sum(1 for (_, what) in found.failures if what.startswith("500: "))
        schema_findings = {k: v for k, v in found.failures.items() if not re.match(r"5\d\d[: ]", k[1])
                           or k[1].split()[0] in {str(c) for c in SERVER_ERRORS_ALLOWED}}
        results[svc] = {"ops": ops, "calls": found.calls, "5xx": five, "5xx_bugs": bad5 + raised,
                        "schema": len(schema_findings), "failing": found.answers_failing,
                        "statuses": dict(sorted(found.statuses.items())), "report": found.report(),
                        "s": time.perf_counter() - t0}
    return results


# ---- 5. worker loss ----------------------------------------------------------------------------------
def probe_loss(redis_url: str, tmp: Path) -> dict:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import importlib

    from lightdome.sim.synthetic import write_synthetic

    bench_worker_loss = importlib.import_module("bench_worker_loss")

    cap = write_synthetic(tmp / "loss-blob", shape="blob")
    return bench_worker_loss.one_run(redis_url, None, cap, tmp)


# ---- main --------------------------------------------------------------------------------------------
def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--redis", default=os.environ.get("LIGHTDOME_REDIS_URL", "redis://127.0.0.1:6379/0"))
    ap.add_argument("--mib", type=int, default=300, help="size of the chunked body (probe memory)")
    ap.add_argument("--examples", type=int, default=10, help="fuzz examples per operation")
    ap.add_argument("--skip", default="", help="comma-separated of: routes, memory, data, fuzz, loss")
    ap.add_argument("--keep", type=Path, default=None, help="use (and keep) this data directory")
    args = ap.parse_args()
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    summary: list[tuple[str, str, str, str]] = []  # probe, figure, before the hardening, outcome

    with tempfile.TemporaryDirectory(prefix="bench-hostile-") as d:
        tmp = Path(d)
        data = args.keep or tmp / "lab"
        prefix = f"bench-hostile-{secrets.token_hex(4)}"
        t0 = time.monotonic()
        stack = Stack(data, args.redis, prefix)
        try:
            stack.wait_up()
            print(f"lightdome up in {time.monotonic() - t0:.1f} s: {stack.url['web']} (ports "
                  f"{min(stack.ports.values())}-{max(stack.ports.values())}), data {data}, prefix {prefix}, "
                  f"pids {stack.pids()}", flush=True)
            known = make_object(stack)
            print(f"object {known['object']!r} from session {known['session']!r} (tiny-8 on the can, job "
                  f"{known['job']}, params {TINY})", flush=True)

            if "routes" not in skip:
                res = probe_routes(stack, known)
                print(f"\n== 1. routes: {len(res['acting'])} acting requests without a token", flush=True)
                for where, op, code, text in res["open"]:
                    print(f"  OPEN {where:12} {op:45} {code} {text!r}")
                n = len(res["open"])
                print(f"acting routes answered other than 401/403 without a token: {n} of "
                      f"{len(res['acting'])}  {verdict(n == 0)}")
                slow = [g for g in res["gets"] if g[3] == 200][:6]
                print("slowest open GETs (no token needed; seconds, answer size):")
                for sec, svc, op, code, size in slow:
                    print(f"  {sec:6.3f} s  {svc:6} {op:50} {code} {size} B")
                costly = [g for g in res["gets"] if g[3] == 200 and g[0] > 0.25]
                print(f"open GETs over 0.25 s: {len(costly)}"
                      + (": " + ", ".join(f"{svc} {op}" for _, svc, op, _, _ in costly) if costly else ""))
                summary.append(("1 acting routes open without a token", str(n),
                                "5+ (dome trigger/capture/scan, /api/truth, plans/estimate)", verdict(n == 0)))

            if "memory" not in skip:
                print(f"\n== 2. memory: {args.mib} MiB chunked POST /v1/jobs", flush=True)
                rows = probe_memory(stack, args.mib)
                worst = 0.0
                for row in rows:
                    target = row["to"]
                    rss0, rss1 = row["rss"][target]
                    h0, h1 = row["hwm"][target]
                    other = "web" if target == "jobs" else "jobs"
                    worst = max(worst, h1 - h0, rss1 - rss0) if not row["token"] else worst
                    print(f"  {target:4} {row['path']:20} token {'yes' if row['token'] else 'no ':3} -> "
                          f"{row['status']} after {row['sent_mib']:.2f} MiB sent in {row['s']:.2f} s"
                          f"{' (Connection: close)' if row['close'] else ''}"
                          f"{' [' + row['error'] + ']' if row['error'] else ''}; {target} VmRSS {rss0:.1f}"
                          f"->{rss1:.1f} MiB (+{rss1 - rss0:.1f}), VmHWM {h0:.1f}->{h1:.1f} (+{h1 - h0:.1f});"
                          f" {other} VmRSS +{row['rss'][other][1] - row['rss'][other][0]:.1f}")
                no_token = [r for r in rows if not r["token"]]
                ok = all(r["status"] == 401 for r in no_token) and worst < 16
                print(f"without a token: answers {[r['status'] for r in no_token]}, largest RSS/HWM rise "
                      f"{worst:.1f} MiB  {verdict(ok)}")
                summary.append((f"2 {args.mib} MiB chunked body, no token", f"{[r['status'] for r in no_token]}"
                                f", +{worst:.1f} MiB", "422, 167->768 MB", verdict(ok)))

            if "data" not in skip:
                print("\n== 3. data-loss cases", flush=True)
                cases = probe_data(stack, known)
                for case, expected, ok, what in cases:
                    print(f"  {verdict(ok)}  {case:34} expected {expected:32} got {what}")
                n_ok = sum(ok for *_, ok, _ in cases)
                print(f"data-loss cases refused as expected: {n_ok} of {len(cases)}  {verdict(n_ok == len(cases))}")
                summary.append(("3 data-loss cases handled", f"{n_ok}/{len(cases)}", "-", verdict(n_ok == len(cases))))

            if "fuzz" not in skip:
                print(f"\n== 4. fuzz: {args.examples} examples per operation, with the token", flush=True)
                res = probe_fuzz(stack, known, args.examples)
                for svc, f in res.items():
                    print(f"  {svc:6} {f['ops']:2} operations, {f['calls']:4} calls in {f['s']:5.1f} s: 5xx answers "
                          f"{f['5xx']} ({f['5xx_bugs']} not 502/503/504 or raised), schema findings {f['schema']}"
                          f" ({f['failing']} failing checks); answers {f['statuses']}", flush=True)
                    if f["report"]:
                        print("    " + f["report"].replace("\n", "\n    "))
                bugs = sum(f["5xx_bugs"] for f in res.values())
                schema_n = sum(f["schema"] for f in res.values())
                print(f"fuzzer: 5xx bugs {bugs}, schema findings {schema_n}  {verdict(bugs == 0 and schema_n == 0)}")
                summary.append(("4 fuzzer 5xx bugs / schema findings", f"{bugs} / {schema_n}", "-",
                                verdict(bugs == 0 and schema_n == 0)))
        finally:
            t1 = time.monotonic()
            stack.stop()
            print(f"\nlightdome up stopped in {time.monotonic() - t1:.1f} s (exit {stack.proc.returncode})",
                  flush=True)

        if "loss" not in skip:
            print("\n== 5. worker loss: SIGKILL of a worker's main process (bench_worker_loss.one_run)", flush=True)
            from lightdome.pipeline.settings import PipelineSettings

            res = probe_loss(args.redis, tmp)
            ok = res["state"] == "succeeded"
            print(f"seconds from SIGKILL until the task is on a worker again: {res['back_on_a_worker_s']} "
                  f"(the workers' visibility timeout {PipelineSettings().visibility_timeout_s} s; job "
                  f"{res['state']})  {verdict(ok)}")
            summary.append(("5 worker loss: back on a worker", f"{res['back_on_a_worker_s']} s", "-", verdict(ok)))

    print("\n| probe | now | before the hardening | outcome |\n|---|---|---|---|")
    for row in summary:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
