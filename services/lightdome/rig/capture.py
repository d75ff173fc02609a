"""``lightdome capture``: one whole session, headless.

Without ``--rig`` it starts, as subprocesses in a private temporary directory: the servo emulator on a pty,
the simulated dome for the scene (unless ``--scene synthetic``), and a rig service configured for them;
then it starts the session over HTTP, follows ``/v1/status`` long-polls with a progress bar, and stops
everything again. The processes are the same ones a lab runs (their command lines come from
:mod:`lightdome.stack.commands`, and :class:`lightdome.stack.supervisor.Supervisor` runs them, with a log per
process), so this is also the end-to-end check.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from lightdome.common.security import validate_name
from lightdome.models.plan import load_plan
from lightdome.models.rig_config import RigConfig
from lightdome.stack import commands
from lightdome.stack.supervisor import ProcessSpec, Supervisor

SAMPLE_SIM_CONFIG = Path(__file__).parent / "configs" / "sim.yaml"


@dataclass
class CaptureOptions:
    scene: str = "synthetic"
    plan: str = "small-24"
    out: Path = Path("capture.zarr")
    time_scale: float = 1.0
    rig_url: str | None = None
    token: str | None = None
    config: Path | None = None
    width: int | None = None  # None: the scene camera's resolution (synthetic: the rig configuration's)
    height: int | None = None
    drop_rate: float = 0.0
    renderer: str = "raycast"  # the simulated dome's renderer: raycast or mitsuba
    resume: bool = False
    progress: bool = True
    startup_timeout_s: float = 60.0


def session_name_for(out: Path) -> str:
    name = out.name[:-5] if out.name.endswith(".zarr") else out.name
    return validate_name(name, "session name (from --out)")


@contextlib.contextmanager
def sim_stack(opts: CaptureOptions, data_dir: Path):
    """Emulator + (dome) + rig service for ``opts``, from the command-line table and under the one
    supervisor (a log per process in the work directory); yields (rig_url, token, supervisor)."""
    work = Path(tempfile.mkdtemp(prefix="ldcap-", dir="/tmp"))  # short paths: unix sockets
    token = secrets.token_urlsafe(16)
    env = {"LIGHTDOME_TOKEN": token}  # the dome and the rig share this session's token
    timeout = opts.startup_timeout_s
    try:
        with open(work / "supervisor.log", "w") as out, \
                Supervisor(out=out, log_dir=work, label="capture", grace_s=15.0) as sup:
            link = work / "dxl"
            cfg = RigConfig.load(opts.config) if opts.config else RigConfig.load(SAMPLE_SIM_CONFIG)
            data = cfg.model_dump(mode="json")
            data["serial"]["port"] = str(link)
            data["time_scale"] = opts.time_scale
            cfg_path = work / "rig.json"
            if opts.scene == "synthetic":
                # no dome: the emulator alone, and the rig's built-in test-pattern camera
                sup.launch(ProcessSpec("servos", commands.argv(commands.servos(
                    link, ids=[ax.id for ax in cfg.axes.values()], baud=cfg.serial.baud,
                    time_scale=opts.time_scale)), env, ready=link.is_symlink,
                    ready_files=(f"{link}.ctl",), ready_timeout_s=timeout))
                data["camera"].update(kind="synthetic", width=opts.width or cfg.camera.width,
                                      height=opts.height or cfg.camera.height)
                data["scanner"]["kind"] = "none"
            else:
                # the simulated dome runs the servo emulator on the link itself and renders at its positions;
                # it picks a free port and writes its URL into the ready file
                cfg_path.write_text(RigConfig.model_validate(data).model_dump_json(indent=2))
                ready = work / "dome.json"

                def dome_url() -> str:
                    return json.loads(ready.read_text())["url"]

                sup.launch(ProcessSpec("dome", commands.argv(commands.dome(
                    scene=opts.scene, config=cfg_path, link=link, port=0, ready_file=ready,
                    time_scale=opts.time_scale, width=opts.width, height=opts.height,
                    renderer=opts.renderer if opts.renderer != "raycast" else None)), env,
                    ready=lambda: _healthy(dome_url()), ready_timeout_s=timeout))
                data["camera"].update(kind="sim", url=dome_url())
                data["scanner"].update(kind="sim", url=dome_url())
            if opts.drop_rate:
                from lightdome.hardware.sim_devices import EmulatorClient

                with EmulatorClient(Path(f"{link}.ctl")) as emu:
                    emu.set_faults(drop_rate=opts.drop_rate)
            cfg_path.write_text(RigConfig.model_validate(data).model_dump_json(indent=2))
            rig_port = commands.free_port()
            rig_url = f"http://127.0.0.1:{rig_port}"
            sup.launch(ProcessSpec("rig", commands.argv(commands.rig(config=cfg_path, data_dir=data_dir,
                                                                     port=rig_port)), env,
                                   health_url=f"{rig_url}/healthz", require_ok=True, ready_timeout_s=timeout))
            yield rig_url, token, sup
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _healthy(url: str) -> bool:
    r = httpx.get(url.rstrip("/") + "/healthz", timeout=2.0)
    return r.status_code == 200 and r.json().get("ok", True)


def follow_session(client: httpx.Client, name: str, progress: bool = True, poll_wait_s: float = 5.0,
                   unreachable_s: float = 120.0, check=None) -> dict:
    """Follow a session through /v1/status long-polls until it finishes; returns its SessionInfo JSON.
    ``check()``, called between polls, raises if a process the session needs has exited."""
    bar = None
    task = None
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                       TextColumn("{task.fields[pose]}"), TimeRemainingColumn())
        bar.start()
        task = bar.add_task(name, total=None, pose="")
    token = "0"  # nothing seen yet
    last_answer = time.monotonic()
    try:
        while True:
            time.sleep(0.2)  # a progress bar needs no more than 5 updates a second
            if check is not None:
                check()
            try:
                r = client.get("/v1/status", params={"since": token, "wait": poll_wait_s},
                               timeout=poll_wait_s + 10)
                r.raise_for_status()
                st = r.json()
                token = st["token"]
                if "session" not in st["changed"]:
                    last_answer = time.monotonic()
                    continue
                info = client.get(f"/v1/sessions/{name}").json()
            except httpx.TransportError as exc:
                # a slow or briefly unreachable rig service: the session goes on there, so only
                # following it is retried (reading status is safe to repeat), up to a deadline
                if time.monotonic() - last_answer > unreachable_s:
                    raise RuntimeError(f"the rig service has not answered for {unreachable_s:.0f} s "
                                       f"({exc!r}); the session may still be running there") from exc
                time.sleep(1.0)
                continue
            last_answer = time.monotonic()
            p = info["progress"]
            if bar is not None:
                pose = p.get("pose") or {}
                bar.update(task, completed=p["frame"], total=p["total"] or None,
                           description=f"{name} ({info['state']})",
                           pose=" ".join(f"{k[0]}={v:.1f}" for k, v in pose.items()))
            if info["state"] == "finished":
                return info
    finally:
        if bar is not None:
            bar.stop()


def run_capture(opts: CaptureOptions) -> dict:
    """Run one session to its end; returns the session's final SessionInfo (JSON dict)."""
    out = Path(opts.out).absolute()
    name = session_name_for(out)
    plan = load_plan(opts.plan)
    if out.exists() and not opts.resume and not opts.rig_url:
        raise ValueError(f"{out} already exists; pass --resume to continue it or choose another --out")
    if opts.rig_url:
        stack = contextlib.nullcontext((opts.rig_url, opts.token, None))
    else:
        out.parent.mkdir(parents=True, exist_ok=True)
        stack = sim_stack(opts, out.parent)
    with stack as (url, token, sup):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        with httpx.Client(base_url=url, headers=headers, timeout=30.0) as client:
            exists = client.get(f"/v1/sessions/{name}")
            if opts.resume and exists.status_code == 200:
                r = client.post(f"/v1/sessions/{name}/resume")
            else:
                r = client.post("/v1/sessions", json={"name": name,
                                                      "plan": plan.model_dump(mode="json", by_alias=True)})
            if r.status_code >= 400:
                raise RuntimeError(f"the rig refused the session ({r.status_code}): {r.json().get('detail')}")
            return follow_session(client, name, progress=opts.progress and sys.stderr.isatty() or
                                  opts.progress and os.environ.get("LIGHTDOME_PROGRESS") == "1",
                                  check=sup.check if sup else None)
