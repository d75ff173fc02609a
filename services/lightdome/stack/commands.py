"""The one table of the services' command lines, and what ``lightdome up`` runs from it.

One function per command gives its arguments after ``lightdome`` (:func:`argv` puts the interpreter in
front). ``lightdome up`` (:func:`build_stack`), ``lightdome capture`` (:mod:`lightdome.rig.capture`), the
tests that start real services and ``docker-compose.yml`` (``tests/system/test_compose.py`` rebuilds each
compose command from this table) all run these command lines, so they cannot drift apart.
"""

from __future__ import annotations

import os
import secrets
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from lightdome.models.rig_config import RigConfig
from lightdome.stack.supervisor import ProcessSpec

LIGHTDOME = [sys.executable, "-m", "lightdome"]  # the console script, without depending on PATH

# process name (as `lightdome up --only` and the supervisor's log name them) -> `lightdome` command
COMMANDS = {"servos": "sim servos", "dome": "sim dome", "rig": "rig", "jobs": "jobs-api", "worker": "worker",
            "render": "render", "web": "web", "up": "up"}

PathLike = str | os.PathLike


def argv(args: list[str]) -> list[str]:
    """``python -m lightdome ARGS``: a command line from the table, runnable without PATH."""
    return [*LIGHTDOME, *args]


def num(x: float) -> str:
    """A number as the command lines write it: ``1`` not ``1.0``, ``0.25`` as is."""
    x = float(x)
    return str(int(x)) if x.is_integer() else repr(x)


def _opt(flag: str, value) -> list[str]:
    """``[flag, value]``, or nothing when value is None."""
    if value is None:
        return []
    return [flag, num(value) if isinstance(value, float) else str(value)]


# ---- the table: one function per command, its arguments after `lightdome` ------------------------------
def servos(link: PathLike, *, ids: list[int], baud: int, time_scale: float) -> list[str]:
    """The servo emulator alone on a pty (``--scene synthetic`` captures: no dome)."""
    return ["sim", "servos", "--link", os.fspath(link), "--ids", ",".join(str(i) for i in ids),
            "--baud", str(baud), "--time-scale", num(time_scale)]


def dome(*, scene: str, config: PathLike, port: int, link: PathLike | None = None, host: str | None = None,
         time_scale: float = 1.0, ready_file: PathLike | None = None, width: int | None = None,
         height: int | None = None, renderer: str | None = None, seed: int | None = None) -> list[str]:
    """The simulated dome: renders the scene, and runs the servo emulator on ``link`` itself (``port`` 0:
    a free one, written with its URL into ``ready_file``)."""
    return ["sim", "dome", "--scene", scene, "--config", os.fspath(config),
            *_opt("--link", link and os.fspath(link)), *_opt("--host", host), "--port", str(port),
            *_opt("--ready-file", ready_file and os.fspath(ready_file)), "--time-scale", num(time_scale),
            *_opt("--width", width), *_opt("--height", height), *_opt("--renderer", renderer),
            *_opt("--seed", seed)]


def rig(*, config: PathLike, data_dir: PathLike, port: int, host: str | None = None,
        token: str | None = None) -> list[str]:
    """The rig service: servos, camera, scanner and capture sessions."""
    return ["rig", "--config", os.fspath(config), "--data-dir", os.fspath(data_dir), *_opt("--host", host),
            "--port", str(port), *_opt("--token", token)]


def jobs_api(*, host: str, port: int, data_root: PathLike, objects_dir: PathLike,
             captures_dir: PathLike) -> list[str]:
    """The job API (queues processing jobs for the workers)."""
    return ["jobs-api", "--host", host, "--port", str(port), "--data-root", os.fspath(data_root),
            "--objects-dir", os.fspath(objects_dir), "--captures-dir", os.fspath(captures_dir)]


def worker(*, concurrency: int = 1, hostname: str | None = None) -> list[str]:
    """A Celery worker for the processing jobs."""
    return ["worker", "--concurrency", str(concurrency), *_opt("--hostname", hostname)]


def render(*, stores: PathLike, port: int, host: str | None = None) -> list[str]:
    """The render service over the BTF stores."""
    return ["render", "--serve", "--stores", os.fspath(stores), *_opt("--host", host), "--port", str(port)]


def web(*, port: int, host: str | None = None, rig_url: str | None = None, jobs_url: str | None = None,
        render_url: str | None = None, captures_dir: PathLike | None = None,
        objects_dir: PathLike | None = None, mode: str | None = None, scene: str | None = None,
        dome_url: str | None = None) -> list[str]:
    """The gateway: the dashboard and a proxy to the services."""
    return ["web", *_opt("--host", host), "--port", str(port), *_opt("--rig-url", rig_url),
            *_opt("--jobs-url", jobs_url), *_opt("--render-url", render_url),
            *_opt("--captures-dir", captures_dir and os.fspath(captures_dir)),
            *_opt("--objects-dir", objects_dir and os.fspath(objects_dir)), *_opt("--mode", mode),
            *_opt("--scene", scene), *_opt("--dome-url", dome_url)]


def up(*, data_dir: PathLike, port: int, only: str | None = None, host: str | None = None,
       scene: str | None = None, width: int | None = None, height: int | None = None,
       time_scale: float | None = None, redis_url: str | None = None, prefix: str | None = None) -> list[str]:
    """``lightdome up``: the whole stack of :func:`build_stack` (or ``only`` some of its processes)."""
    return ["up", *_opt("--only", only), "--data-dir", os.fspath(data_dir), *_opt("--host", host),
            "--port", str(port), *_opt("--scene", scene), *_opt("--width", width), *_opt("--height", height),
            *_opt("--time-scale", None if time_scale is None else float(time_scale)),
            *_opt("--redis-url", redis_url), *_opt("--prefix", prefix)]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (for a process started next)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    """Whether ``port`` on 127.0.0.1 can be bound now."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def free_stack_port() -> int:
    """A port P for ``lightdome up --port P`` whose stack ports (:meth:`StackOptions.ports`) are all free now."""
    while True:
        port = free_port()
        if all(port_is_free(p) for p in StackOptions.ports(port).values()):
            return port


# ---- `lightdome up`: the processes of one lab machine -----------------------------------------------
@dataclass
class StackOptions:
    data_dir: Path = Path("lightdome-data")
    host: str = "127.0.0.1"
    web_port: int = 8080
    rig_port: int = 8001
    jobs_port: int = 8002
    render_port: int = 8003
    dome_port: int = 8765
    scene: str = "can"
    rig_config: Path | None = None  # a hardware rig configuration: no simulated dome
    redis_url: str | None = None  # None: the embedded (SQLite) broker
    prefix: str | None = None  # queue / Redis key prefix (several installations on one Redis)
    workers: int = 1
    time_scale: float = 1.0
    width: int | None = None  # simulated camera size (default: the scene's)
    height: int | None = None
    token: str | None = None
    extra_env: dict[str, str] = field(default_factory=dict)

    @staticmethod
    def ports(port: int) -> dict[str, int]:
        """``lightdome up --port P``: the dashboard on P, the services on the next ports."""
        return {"web": port, "rig": port + 1, "jobs": port + 2, "render": port + 3, "dome": port + 4}

    @classmethod
    def on_port(cls, port: int, **kw) -> StackOptions:
        p = cls.ports(port)
        return cls(web_port=p["web"], rig_port=p["rig"], jobs_port=p["jobs"], render_port=p["render"],
                   dome_port=p["dome"], **kw)

    @property
    def captures_dir(self) -> Path:
        return self.data_dir / "captures"

    @property
    def objects_dir(self) -> Path:
        return self.data_dir / "objects"

    @property
    def run_dir(self) -> Path:
        return self.data_dir / "run"

    def url(self, port: int) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{port}"


def ensure_token(opts: StackOptions) -> str:
    """The token every service shares: the given one, else a fresh random one for this run."""
    if not opts.token:
        opts.token = secrets.token_urlsafe(18)
    return opts.token


def sim_rig_config(opts: StackOptions) -> RigConfig:
    """Rig configuration for the simulated dome: the emulator's pty link, the dome's camera and scanner."""
    dome_url = opts.url(opts.dome_port)
    return RigConfig.model_validate({
        "name": f"sim-{opts.scene}", "mode": "sim",
        "serial": {"port": str((opts.run_dir / "servos").resolve()), "baud": 1_000_000},
        "camera": {"kind": "sim", "url": dome_url}, "scanner": {"kind": "sim", "url": dome_url},
        "time_scale": opts.time_scale,
    })


def write_rig_config(opts: StackOptions) -> Path:
    path = opts.run_dir / "rig.yaml"
    path.write_text(yaml.safe_dump(sim_rig_config(opts).model_dump(mode="json"), sort_keys=False))
    return path


def broker_env(opts: StackOptions) -> dict[str, str]:
    """Broker for the job API and the workers (lightdome.pipeline.settings): Redis when given, else the
    embedded SQLite broker and job board in run/broker."""
    # An empty LIGHTDOME_REDIS_URL (not an absent one) so that one inherited from the shell cannot leak in.
    env = {"LIGHTDOME_DATA_DIR": str((opts.run_dir / "broker").resolve()),
           "LIGHTDOME_REDIS_URL": opts.redis_url or ""}
    if opts.prefix:
        env["LIGHTDOME_PREFIX"] = opts.prefix
    return env


def build_stack(opts: StackOptions) -> list[ProcessSpec]:
    """The processes of one machine in start order (each wave waits for the previous ones to be healthy)."""
    token = ensure_token(opts)
    for d in (opts.captures_dir, opts.objects_dir, opts.run_dir):
        d.mkdir(parents=True, exist_ok=True)
    env = {"LIGHTDOME_TOKEN": token, **broker_env(opts), **opts.extra_env}
    captures, objects = opts.captures_dir.resolve(), opts.objects_dir.resolve()
    specs: list[ProcessSpec] = []
    hardware = opts.rig_config is not None
    if hardware:
        cfg_path = opts.rig_config
    else:
        cfg_path = write_rig_config(opts)
        specs.append(ProcessSpec("dome", argv(dome(
            scene=opts.scene, config=cfg_path, link=(opts.run_dir / "servos").resolve(), host=opts.host,
            port=opts.dome_port, time_scale=opts.time_scale, width=opts.width, height=opts.height)), env,
            health_url=f"{opts.url(opts.dome_port)}/healthz"))
    # Wave 1 needs the dome's pty; the rest of wave 1 is independent, so it starts together.
    specs.append(ProcessSpec("rig", argv(rig(config=cfg_path, data_dir=captures, host=opts.host,
                                             port=opts.rig_port)), env,
                             health_url=f"{opts.url(opts.rig_port)}/healthz", wave=1))
    specs.append(ProcessSpec("jobs", argv(jobs_api(host=opts.host, port=opts.jobs_port,
                                                   data_root=opts.data_dir.resolve(), objects_dir=objects,
                                                   captures_dir=captures)), env,
                             health_url=f"{opts.url(opts.jobs_port)}/healthz", wave=1))
    for i in range(opts.workers):
        specs.append(ProcessSpec(f"worker-{i + 1}", argv(worker(hostname=f"worker-{i + 1}@%h")), env, wave=1))
    specs.append(ProcessSpec("render", argv(render(stores=objects, host=opts.host, port=opts.render_port)), env,
                             health_url=f"{opts.url(opts.render_port)}/healthz", wave=1))
    web_env = {**env, "LIGHTDOME_MODE": "hardware" if hardware else "sim"}
    urls = {"rig_url": opts.url(opts.rig_port), "jobs_url": opts.url(opts.jobs_port),
            "render_url": opts.url(opts.render_port)}
    where = {"mode": "hardware"} if hardware else {"scene": opts.scene, "dome_url": opts.url(opts.dome_port)}
    specs.append(ProcessSpec("web", argv(web(host=opts.host, port=opts.web_port, **urls, captures_dir=captures,
                                             objects_dir=objects, **where)), web_env,
                             health_url=f"{opts.url(opts.web_port)}/healthz", wave=2))
    return specs
