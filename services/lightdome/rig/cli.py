"""``lightdome rig`` (the rig service) and ``lightdome capture`` (a whole session, headless)."""

from __future__ import annotations

from pathlib import Path

import typer

from lightdome.common.settings import default_token


def register(app: typer.Typer) -> None:
    @app.command("rig")
    def rig_cmd(
        config: Path = typer.Option(None, "--config", "-c", help="rig configuration (YAML/JSON); default: the "
                                    "built-in sim rig (emulator link /tmp/lightdome-servos)"),
        host: str = typer.Option("127.0.0.1", "--host", help="address to bind"),
        port: int = typer.Option(8001, "--port", help="TCP port"),
        token: str = typer.Option(None, "--token", help="bearer token for actions that move hardware or "
                                  "change data (env LIGHTDOME_TOKEN)"),
        data_dir: Path = typer.Option(Path("data/captures"), "--data-dir", help="where session stores go"),
        log_level: str = typer.Option("warning", "--log-level", help="uvicorn log level"),
    ) -> None:
        """Serve the rig controller: servos, camera, scanner and capture sessions (HTTP API under /v1)."""
        import uvicorn

        from lightdome.common.observability import setup_logging
        from lightdome.rig.app import RigSettings, create_app

        setup_logging("rig")  # lightdome.* loggers as JSON lines on stderr

        tok = token or default_token()
        if not tok:
            typer.echo("warning: no --token or LIGHTDOME_TOKEN: actions that move hardware are unprotected",
                       err=True)
        settings = RigSettings(config=str(config) if config else None, data_dir=str(data_dir), host=host,
                               port=port, token=tok)
        from lightdome.common.settings import KEEP_ALIVE_S
        uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, timeout_keep_alive=KEEP_ALIVE_S)

    @app.command("capture")
    def capture_cmd(
        scene: str = typer.Option("can", "--scene", help="scene name or file for the simulated dome; "
                                  "'synthetic': no dome, a test-pattern camera"),
        plan: str = typer.Option("small-24", "--plan", help="built-in plan name (tiny-8, small-24, paper-72, "
                                 "dense-384, dense-1080, dense-2016) or a plan file (YAML/JSON)"),
        out: Path = typer.Option(..., "--out", help="capture store to write, <name>.zarr"),
        time_scale: float = typer.Option(1.0, "--time-scale", help="sim time scale: virtual seconds per real "
                                         "second (1 real time, 10 ten times faster, 0 as fast as possible)"),
        rig: str = typer.Option(None, "--rig", help="URL of a running rig service to use instead of starting "
                                "one (the store then lands in that rig's data directory)"),
        token: str = typer.Option(None, "--token", help="bearer token of the rig given by --rig "
                                  "(env LIGHTDOME_TOKEN)"),
        config: Path = typer.Option(None, "--config", help="rig configuration to start from (sim mode)"),
        width: int | None = typer.Option(None, "--width", min=8, max=4096,
                                         help="image width (default: the scene camera's, e.g. 640 for the can; "
                                              "with --scene synthetic the rig configuration's camera)"),
        height: int | None = typer.Option(None, "--height", min=8, max=4096,
                                          help="image height (default: the scene camera's / the configuration's)"),
        renderer: str = typer.Option("raycast", "--renderer", help="the simulated dome's renderer: raycast "
                                     "(the simulator's ray caster) or mitsuba (Mitsuba 3, its own BSDFs)"),
        drop_rate: float = typer.Option(0.0, "--drop-rate", help="servo emulator: fraction of lost replies"),
        resume: bool = typer.Option(False, "--resume", help="continue an existing store instead of failing"),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
    ) -> None:
        """Run a whole capture session headless: servo emulator, simulated dome and rig service are started
        for it (or --rig URL), with a progress bar. Exit status 0 only if the session succeeded."""
        from lightdome.rig.capture import CaptureOptions, run_capture

        opts = CaptureOptions(scene=scene, plan=plan, out=out, time_scale=time_scale, rig_url=rig,
                              token=token or default_token(), config=config, width=width, height=height,
                              drop_rate=drop_rate, resume=resume, progress=not quiet, renderer=renderer)
        if renderer not in ("raycast", "mitsuba"):
            raise typer.BadParameter("choose raycast or mitsuba", param_hint="--renderer")
        try:
            info = run_capture(opts)
        except (ValueError, RuntimeError, TimeoutError, OSError) as exc:
            typer.echo(f"capture failed: {exc}", err=True)
            raise typer.Exit(2) from exc
        typer.echo(f"session {info['name']}: {info['exit_status']}"
                   + (f" ({info['reason']})" if info.get("reason") else "")
                   + f"; {info['progress']['frame']}/{info['progress']['total']} frames in {info['store']}")
        if info["exit_status"] != "success":
            raise typer.Exit(1)
