"""What ``lightdome up`` runs: the processes of one lab machine, their ports, files and commands.

This is the one place that knows each service's command line, so ``lightdome up``, the system tests
and ``docker-compose.yml`` (checked by ``tests/system/test_compose.py``) all run the same commands.
"""

from __future__ import annotations

import secrets
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from lightdome.models.rig_config import RigConfig
from lightdome.web.supervisor import ProcessSpec

LIGHTDOME = [sys.executable, "-m", "lightdome"]  # the console script, without depending on PATH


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
    dome = opts.url(opts.dome_port)
    return RigConfig.model_validate({
        "name": f"sim-{opts.scene}", "mode": "sim",
        "serial": {"port": str((opts.run_dir / "servos").resolve()), "baud": 1_000_000},
        "camera": {"kind": "sim", "url": dome}, "scanner": {"kind": "sim", "url": dome},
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
    """The processes of one machine in start order (each waits for the previous ones to be healthy)."""
    token = ensure_token(opts)
    for d in (opts.captures_dir, opts.objects_dir, opts.run_dir):
        d.mkdir(parents=True, exist_ok=True)
    env = {"LIGHTDOME_TOKEN": token, **broker_env(opts), **opts.extra_env}
    specs: list[ProcessSpec] = []
    hardware = opts.rig_config is not None
    if hardware:
        cfg_path = opts.rig_config
    else:
        cfg_path = write_rig_config(opts)
        specs.append(ProcessSpec(
            "dome", [*LIGHTDOME, *dome_args(opts, cfg_path)], env,
            health_url=f"{opts.url(opts.dome_port)}/healthz"))
    # Wave 1 needs the dome's pty; the rest of wave 1 is independent, so it starts together.
    specs.append(ProcessSpec("rig", [*LIGHTDOME, *rig_args(opts, cfg_path)], env,
                             health_url=f"{opts.url(opts.rig_port)}/healthz", wave=1))
    specs.append(ProcessSpec("jobs", [*LIGHTDOME, *jobs_args(opts)], env,
                             health_url=f"{opts.url(opts.jobs_port)}/healthz", wave=1))
    for i in range(opts.workers):
        specs.append(ProcessSpec(f"worker-{i + 1}", [*LIGHTDOME, *worker_args(opts, i)], env, wave=1))
    specs.append(ProcessSpec("render", [*LIGHTDOME, *render_args(opts)], env,
                             health_url=f"{opts.url(opts.render_port)}/healthz", wave=1))
    web_env = {**env, "LIGHTDOME_MODE": "hardware" if hardware else "sim"}
    specs.append(ProcessSpec("web", [*LIGHTDOME, *web_args(opts, hardware)], web_env,
                             health_url=f"{opts.url(opts.web_port)}/healthz", wave=2))
    return specs


# ---- one function per service: the command line after `lightdome` -------------------------------------
def dome_args(opts: StackOptions, config: Path) -> list[str]:
    return ["sim", "dome", "--scene", opts.scene, "--config", str(config),
            "--link", str((opts.run_dir / "servos").resolve()),
            "--host", opts.host, "--port", str(opts.dome_port), "--time-scale", str(opts.time_scale),
            *(["--width", str(opts.width)] if opts.width else []),
            *(["--height", str(opts.height)] if opts.height else [])]


def rig_args(opts: StackOptions, config: Path) -> list[str]:
    return ["rig", "--config", str(config), "--data-dir", str(opts.captures_dir.resolve()),
            "--host", opts.host, "--port", str(opts.rig_port)]


def jobs_args(opts: StackOptions) -> list[str]:
    return ["jobs-api", "--host", opts.host, "--port", str(opts.jobs_port),
            "--data-root", str(opts.data_dir.resolve()), "--objects-dir", str(opts.objects_dir.resolve()),
            "--captures-dir", str(opts.captures_dir.resolve())]


def worker_args(opts: StackOptions, index: int) -> list[str]:
    return ["worker", "--concurrency", "1", "--hostname", f"worker-{index + 1}@%h"]


def render_args(opts: StackOptions) -> list[str]:
    return ["render", "--serve", "--stores", str(opts.objects_dir.resolve()),
            "--host", opts.host, "--port", str(opts.render_port)]


def web_args(opts: StackOptions, hardware: bool) -> list[str]:
    args = ["web", "--host", opts.host, "--port", str(opts.web_port),
            "--rig-url", opts.url(opts.rig_port), "--jobs-url", opts.url(opts.jobs_port),
            "--render-url", opts.url(opts.render_port),
            "--captures-dir", str(opts.captures_dir.resolve()),
            "--objects-dir", str(opts.objects_dir.resolve())]
    if not hardware:
        args += ["--scene", opts.scene, "--dome-url", opts.url(opts.dome_port)]
    else:
        args += ["--mode", "hardware"]
    return args
