"""A job across machines: this machine's own network namespaces as the hosts of a small lab.

Four hosts, each a network namespace with its own address on one bridge (veth pairs; the test itself, in
the root namespace, has the bridge's address .1): ``redis`` (.2, a private ``redis-server``), ``s3`` (.3,
moto's S3-compatible server), and two worker hosts ``a`` (.4) and ``b`` (.5), each running ``lightdome
worker --redis redis://10.x.y.2:6379/0 --s3-endpoint http://10.x.y.3:5000`` (credentials in ``AWS_*``), the
command the README gives for adding a worker machine. Nothing is shared but the network: the capture
and its scan are uploaded to S3, the BTF store is written there (``s3://…`` URLs throughout), the job is
submitted through the job API (in the test's process) and followed through it.

Once a block task has started on each worker host (each worker's log says it received one; the chord's
blocks are slowed by ``fault_delay_s`` so both are mid-block), and with the chord unfinished:

- host ``a`` is cut off: its link to the bridge goes down (``ip link set VETH down``), as a pulled cable or
  a dead switch port would do. Its worker lives on but reaches neither Redis nor S3; its lease renewals
  fail, so its block comes back one visibility timeout later to a worker that does reach Redis.
- host ``b``'s worker main process is SIGKILLed (an OOM kill; its pool child dies with it), and a
  replacement worker is started on ``b``, as systemd's ``Restart=`` or compose's ``restart:
  unless-stopped`` would.

The job must then succeed on the replacement alone, with ``a`` still cut off (a lab cannot count on a
partition healing in time), and its store must equal array for array a one-host run of the same capture
(``run_inline`` in the test's process, from the same S3 capture to another S3 store, on a thread while the
cluster's job runs). Then the partition
heals, as partitions do: ``a``'s link comes back and its stale block ends (its S3 call fails: the task is
ignored as over, or retried and the retried copy skipped as already done). The finished job must stay
succeeded and its store (on S3 written in place: ``out`` itself) keep ``status: success`` and the same
arrays: before the fix that came with this test, the stale copy's failure marked the finished store
``failed``.

Not covered: a stale block that is past its reads when cut off and writes its chunks after ``fill``
(this one is cut off before or during the sleep at the start of its block, before any read or write).

Needs root and ``ip netns`` (skipped otherwise). About 2 min on two idle cores (4 when they are shared).
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from tests.conftest import REPO, wait_for
from tests.pipeline.conftest import SMALL, assert_same_arrays

pytestmark = [pytest.mark.cluster, pytest.mark.slow, pytest.mark.timeout(540)]

S3_PORT = 5000
CREDENTIALS = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
VISIBILITY_TIMEOUT = 6  # s: a dead or cut-off worker's block comes back this long after its last renewal
BLOCK_DELAY = 3.0  # s of sleep at the start of every block of the cluster's job: time to act mid-block
PARAMS = {**SMALL, "block_size": 16}  # three blocks: one for each worker host, one left for the replacement
TOKEN = "cluster-test-token"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


@dataclass
class Proc:
    name: str
    proc: subprocess.Popen
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def kill_all(self) -> None:
        """SIGKILL its whole process group (it was started in its own session), then reap it."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)


@dataclass
class Host:
    name: str
    ns: str
    veth: str  # the end on the bridge, in the root namespace: set it down to cut the host off
    ip: str


@dataclass
class Lab:
    tag: str
    subnet: ipaddress.IPv4Network
    logs: Path
    bridge: str
    hosts: dict[str, Host] = field(default_factory=dict)
    procs: list[Proc] = field(default_factory=list)
    redis_url: str = ""
    s3_url: str = ""

    def addr(self, n: int) -> str:
        return str(self.subnet.network_address + n)

    def add_host(self, name: str, n: int) -> Host:
        ns, veth, peer = f"{self.tag}-{name}", f"{self.tag}{name}h", f"{self.tag}{name}n"
        host = Host(name, ns, veth, self.addr(n))
        _ip("netns", "add", ns)
        self.hosts[name] = host
        _ip("link", "add", veth, "type", "veth", "peer", "name", peer)
        _ip("link", "set", peer, "netns", ns)
        _ip("link", "set", veth, "master", self.bridge, "up")
        _ip("-n", ns, "addr", "add", f"{host.ip}/{self.subnet.prefixlen}", "dev", peer)
        _ip("-n", ns, "link", "set", peer, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        return host

    def start(self, host: str, name: str, argv: list[str], env: dict | None = None) -> Proc:
        """Start ``argv`` on ``host`` (``ip netns exec`` execs it: the process's pid is the command's)."""
        log = self.logs / f"{name}.log"
        fh = open(log, "ab")
        try:
            proc = subprocess.Popen(["ip", "netns", "exec", self.hosts[host].ns, *argv], stdout=fh,
                                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO,
                                    env=env or os.environ.copy(), start_new_session=True)
        finally:
            fh.close()
        p = Proc(name, proc, log)
        self.procs.append(p)
        return p

    def cut_off(self, host: str) -> None:
        _ip("link", "set", self.hosts[host].veth, "down")

    def heal(self, host: str) -> None:
        _ip("link", "set", self.hosts[host].veth, "up")

    def dump(self, chars: int = 4000) -> str:
        return "\n".join(f"----- {p.name} (exit {p.proc.poll()}) {p.log}\n{p.text()[-chars:]}" for p in self.procs)

    def close(self) -> None:
        for p in reversed(self.procs):
            p.kill_all()
        for h in self.hosts.values():
            _ip("netns", "del", h.ns, check=False)  # takes the host's veth pair with it
            _ip("link", "del", h.veth, check=False)
        _ip("link", "del", self.bridge, check=False)


def _free_subnet() -> ipaddress.IPv4Network:
    used = [ipaddress.ip_network(line.split()[0], strict=False)
            for line in _ip("-4", "route", "show", "table", "all").stdout.splitlines()
            if line and line.split()[0][0].isdigit()]
    for _ in range(100):
        net = ipaddress.ip_network(f"10.{random.randint(160, 250)}.{random.randint(0, 255)}.0/24")
        if not any(net.overlaps(u) for u in used if u.prefixlen > 0):
            return net
    raise RuntimeError("no free 10.x.y.0/24 for the test's bridge")


def _can_use_netns() -> str | None:
    """Why this machine cannot run the test (None: it can)."""
    if os.geteuid() != 0:
        return "needs root: it creates network namespaces, veth pairs and a bridge"
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` (ip netns)"
    probe = f"ldp{uuid.uuid4().hex[:8]}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"`ip netns add` is unavailable here: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@pytest.fixture
def lab(request):
    """The hosts, with Redis and the S3 server started; everything is removed at the end, even on failure."""
    reason = _can_use_netns()
    if reason:
        pytest.skip(reason)
    pytest.importorskip("moto")
    pytest.importorskip("s3fs")
    artifacts_dir = request.getfixturevalue("artifacts_dir")
    tag = f"ld{uuid.uuid4().hex[:5]}"  # interface names stay under 15 characters: ldXXXXXah
    net = _free_subnet()
    logs = artifacts_dir / tag
    logs.mkdir(parents=True, exist_ok=True)
    lab = Lab(tag, net, logs, bridge=f"{tag}br")
    try:
        _ip("link", "add", lab.bridge, "type", "bridge")
        _ip("addr", "add", f"{lab.addr(1)}/{net.prefixlen}", "dev", lab.bridge)
        _ip("link", "set", lab.bridge, "up")
        for n, name in enumerate(("redis", "s3", "a", "b"), start=2):
            lab.add_host(name, n)
        redis_ip, s3_ip = lab.hosts["redis"].ip, lab.hosts["s3"].ip
        lab.start("redis", "redis", ["redis-server", "--bind", redis_ip, "--port", "6379", "--save", "",
                                     "--appendonly", "no", "--protected-mode", "no"])
        moto = shutil.which("moto_server", path=str(Path(sys.executable).parent)) or "moto_server"
        lab.start("s3", "s3", [moto, "-H", s3_ip, "-p", str(S3_PORT)])
        lab.redis_url = f"redis://{redis_ip}:6379/0"
        lab.s3_url = f"http://{s3_ip}:{S3_PORT}"

        import redis

        def redis_up():
            client = redis.Redis.from_url(lab.redis_url, socket_timeout=1, socket_connect_timeout=1)
            try:
                return client.ping()
            finally:
                client.close()
        wait_for(redis_up, 30, interval=0.2, what=f"redis-server on host redis ({redis_ip})")
        wait_for(lambda: httpx.get(lab.s3_url, timeout=1).status_code < 500, 60, interval=0.3,
                 what=f"moto's S3 server on host s3 ({s3_ip})")
        yield lab
    except BaseException:
        print(lab.dump())
        raise
    finally:
        lab.close()


def _worker(lab: Lab, host: str, name: str, prefix: str) -> Proc:
    """Start ``lightdome worker`` on ``host``, as a lab starts one on a new machine (README, deploy)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("FSSPEC_", "AWS_"))}
    env.update(CREDENTIALS, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(REPO / "services"), *filter(None, [env.get("PYTHONPATH")])]))
    argv = [sys.executable, "-m", "lightdome", "worker", "--redis", lab.redis_url, "--s3-endpoint", lab.s3_url,
            "--prefix", prefix, "--concurrency", "1", "--visibility-timeout", str(VISIBILITY_TIMEOUT),
            "--hostname", f"{name}@host-{host}", "--loglevel", "INFO"]
    return lab.start(host, name, argv, env)


def _ready(*workers: Proc) -> None:
    def ready():
        for w in workers:
            assert w.proc.poll() is None, f"worker {w.name} exited ({w.proc.returncode})"
        return all(" ready." in w.text() for w in workers)
    wait_for(ready, 120, interval=0.2, what=f"workers {[w.name for w in workers]} to be ready")


def _received_block(w: Proc) -> bool:
    return "Task lightdome.pipeline.block[" in w.text()


def _last_block_ended(w: Proc) -> str | None:
    """How the last block task ``w`` received ended, as its log says (None: not yet)."""
    after = w.text().rsplit("Task lightdome.pipeline.block[", 1)[-1]
    return next((k for k in ("succeeded", " retry: ", " ignored", "raised", "ERROR") if k in after), None)


@contextlib.contextmanager
def _logs_on_failure(lab: Lab):
    try:
        yield
    except BaseException:
        print(lab.dump())  # pytest shows it with the failure; the whole logs stay in lab.logs
        raise


def test_job_survives_a_host_cut_off_and_a_worker_killed_and_equals_a_one_host_run(lab, monkeypatch, tmp_path):
    import fsspec
    import s3fs
    from fastapi.testclient import TestClient

    from lightdome.models.jobs import JobRequest, PipelineParams
    from lightdome.pipeline import stages
    from lightdome.pipeline.api import create_app
    from lightdome.pipeline.settings import PipelineSettings
    from lightdome.sim.synthetic import write_synthetic

    t_start = time.monotonic()
    opts = {"key": "test", "secret": "test", "endpoint_url": lab.s3_url}
    monkeypatch.setitem(fsspec.config.conf, "s3", opts)  # the test's side: what --s3-endpoint gives a worker
    fs = s3fs.S3FileSystem(**opts)
    bucket = f"{lab.tag}-lab"
    fs.mkdir(bucket)
    local = write_synthetic(tmp_path / "blob", shape="blob")  # capture.zarr, scan.ply, scan.truth.json
    fs.put(local["capture"], f"{bucket}/captures/blob.zarr", recursive=True)
    for name in ("scan.ply", "scan.truth.json"):
        fs.put(str(tmp_path / "blob" / name), f"{bucket}/captures/{name}")
    capture, scan = f"s3://{bucket}/captures/blob.zarr", f"s3://{bucket}/captures/scan.ply"
    out, reference = f"s3://{bucket}/objects/blob.zarr", f"s3://{bucket}/objects/blob-one-host.zarr"

    prefix = f"ldcluster-{lab.tag}"
    # the same capture on one host, in this process, from S3 to S3: run beside the cluster's job (which
    # spends most of its time on one core, or asleep in its blocks), compared with its store at the end
    spec = JobRequest(capture=capture, scan=scan, out=reference, params=PipelineParams(**PARAMS)).model_dump()
    with _logs_on_failure(lab), ThreadPoolExecutor(1) as pool:
        one_host = pool.submit(stages.run_inline, spec)
        wa, wb = _worker(lab, "a", "wa", prefix), _worker(lab, "b", "wb", prefix)
        _ready(wa, wb)
        settings = PipelineSettings(redis_url=lab.redis_url, prefix=prefix, token=TOKEN)
        api = TestClient(create_app(settings))
        auth = {"Authorization": f"Bearer {TOKEN}"}
        r = api.post("/v1/jobs", headers=auth, json={"capture": capture, "scan": scan, "out": out,
                                                    "params": {**PARAMS, "fault_delay_s": BLOCK_DELAY}})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]

        def job() -> dict:
            got = api.get(f"/v1/jobs/{job_id}", headers=auth)
            assert got.status_code == 200, got.text
            rec = got.json()
            assert rec["state"] not in ("failed", "cancelled"), rec
            return rec

        assert job()["n_blocks"] >= 3, "the chord needs blocks left over for the replacement worker"
        wait_for(lambda: _received_block(wa) and _received_block(wb) and job()["stage"] == "blocks", 240,
                 interval=0.1, what="a block task started on each worker host")
        lab.cut_off("a")
        os.kill(wb.proc.pid, signal.SIGKILL)  # the main process only, as an OOM killer would
        wb.proc.wait(10)
        rec = job()
        assert rec["blocks_done"] < rec["n_blocks"], "the faults must come mid-chord"
        wb2 = _worker(lab, "b", "wb2", prefix)  # the restart a supervisor would do
        _ready(wb2)

        def finished():
            rec = job()
            return rec["state"] == "succeeded"
        wait_for(finished, 240, interval=0.5, what=f"job {job_id} to succeed with host a cut off")
        assert wa.proc.poll() is None, "host a's worker was cut off, not stopped"
        assert "lightdome.pipeline.block[" in wb2.text() and "succeeded" in wb2.text()
        cluster_s = time.monotonic() - t_start

        st = api.get(f"/v1/jobs/{job_id}", headers=auth).json()
        assert st["blocks_done"] == st["n_blocks"]
        one_host.result()
        import zarr

        assert zarr.open_group(out, mode="r").attrs["status"] == "success"
        assert_same_arrays(out, reference)
        # the partition heals: host a's stale block ends, and nothing about the finished job changes
        lab.heal("a")
        ended = wait_for(lambda: _last_block_ended(wa), 240, interval=0.5,
                         what="host a's stale block to end once its link is back")
        if ended == " retry: ":  # its retried copy runs somewhere and is skipped: the block is done
            wait_for(lambda: any("'skipped': True" in w.text() for w in (wa, wb2)), 120, interval=0.5,
                     what="the retried copy of host a's block to be skipped")
        assert job()["state"] == "succeeded"
        assert zarr.open_group(out, mode="r").attrs["status"] == "success"
        assert_same_arrays(out, reference)
        print(f"host a's stale block: {ended.strip()}")
        print(f"cluster job {cluster_s:.0f} s, whole test {time.monotonic() - t_start:.0f} s")
        # the job API's Celery results (cycles) unsubscribe from the lab's Redis when collected: now, while
        # it is still there, not in a later test once the namespaces are gone
        import gc

        api.close()
        gc.collect()
