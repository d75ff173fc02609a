"""``lightdome web`` (gateway + dashboard) and ``lightdome up`` (the whole lab on one machine)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("web")
    def web_cmd(
        host: str = typer.Option("127.0.0.1", help="address to bind (127.0.0.1: this machine only)"),
        port: int = typer.Option(8080, help="port of the gateway and dashboard"),
        rig_url: str = typer.Option(None, envvar="LIGHTDOME_RIG_URL", help="rig service base URL"),
        jobs_url: str = typer.Option(None, envvar="LIGHTDOME_JOBS_URL", help="job API base URL"),
        render_url: str = typer.Option(None, envvar="LIGHTDOME_RENDER_URL", help="render service base URL"),
        dome_url: str = typer.Option(None, envvar="LIGHTDOME_DOME_URL",
                                     help="simulated dome base URL (the scan's true transform for jobs)"),
        mode: str = typer.Option("sim", envvar="LIGHTDOME_MODE",
                                 help="'sim' (ground truth offered on the Render page) or 'hardware'"),
        scene: str = typer.Option(None, envvar="LIGHTDOME_SCENE", help="scene of the simulated dome"),
        captures_dir: Path = typer.Option(None, envvar="LIGHTDOME_CAPTURES_DIR",
                                          help="where the rig writes capture stores"),
        objects_dir: Path = typer.Option(None, envvar="LIGHTDOME_OBJECTS_DIR",
                                         help="where processing writes BTF stores (names the job's output)"),
        static_dir: Path = typer.Option(None, help="dashboard files (default: the installed package's lightdome/web/dashboard)"),
    ) -> None:
        """Serve the web gateway and the browser dashboard: one origin in front of rig, jobs and render.

        The token comes from LIGHTDOME_TOKEN; the gateway forwards it to the backends, which check it.
        """
        import logging

        import uvicorn

        from lightdome.web.gateway import JsonFormatter, create_app

        # JSON lines from the gateway itself (one per proxied request); uvicorn keeps its own format
        handler = logging.StreamHandler()
        handler.setFormatter(JsonFormatter())
        web_log = logging.getLogger("lightdome.web")
        web_log.addHandler(handler)
        web_log.setLevel(logging.INFO)
        web_log.propagate = False
        from lightdome.web.settings import GatewaySettings

        kw = dict(host=host, port=port, rig_url=rig_url, jobs_url=jobs_url, render_url=render_url, dome_url=dome_url,
                  mode=mode, scene=scene, captures_dir=captures_dir, objects_dir=objects_dir)
        if static_dir is not None:
            kw["static_dir"] = static_dir
        try:
            settings = GatewaySettings(**kw)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        from lightdome.common.settings import KEEP_ALIVE_S
        uvicorn.run(create_app(settings), host=host, port=port, log_level="info", access_log=False, timeout_keep_alive=KEEP_ALIVE_S)

    @app.command("up")
    def up_cmd(
        data_dir: Path = typer.Option(Path("lightdome-data"), help="captures/, objects/ and run/ go here"),
        scene: str = typer.Option("can", help="scene of the simulated dome (built-in name or file)"),
        config: Path = typer.Option(None, "--config", exists=True, dir_okay=False,
                                    help="hardware rig configuration: use the real rig, no simulated dome"),
        redis_url: str = typer.Option(None, envvar="LIGHTDOME_REDIS_URL",
                                      help="Redis broker for the workers (default: the embedded broker)"),
        workers: int = typer.Option(1, min=1, max=32, help="number of worker processes"),
        time_scale: float = typer.Option(1.0, min=0.0, help="simulated dome: 1 real time, 0 instant"),
        width: int = typer.Option(None, min=8, help="simulated camera width (default: the scene's)"),
        height: int = typer.Option(None, min=8, help="simulated camera height (default: the scene's)"),
        host: str = typer.Option("127.0.0.1", help="address every service binds"),
        port: int = typer.Option(8080, help="port of the dashboard; the services take the next ones"),
        token: str = typer.Option(None, envvar="LIGHTDOME_TOKEN",
                                  help="bearer token for actions (default: a fresh one, printed)"),
        prefix: str = typer.Option(None, envvar="LIGHTDOME_PREFIX",
                                   help="queue / Redis key prefix (several installations on one Redis)"),
        only: str = typer.Option(None, help="run only these processes, comma-separated, of: dome, rig, "
                                            "jobs, worker, render, web (e.g. the compose file's sim rig "
                                            "runs 'dome,rig')"),
    ) -> None:
        """Start the whole lab on this machine: simulated dome (unless --config names a hardware rig),
        rig service, job API, worker(s), render service and the web dashboard. Ctrl-C stops them all."""
        from lightdome.stack.commands import StackOptions, build_stack
        from lightdome.stack.supervisor import Supervisor

        opts = StackOptions.on_port(port, data_dir=data_dir, host=host, scene=scene, rig_config=config,
                                    redis_url=redis_url, workers=workers, time_scale=time_scale, width=width,
                                    height=height, token=token, prefix=prefix)
        specs = build_stack(opts)
        if only:
            wanted = {w.strip() for w in only.split(",") if w.strip()}
            known = {s.name.split("-")[0] for s in specs}
            if wanted - known:
                raise typer.BadParameter(f"unknown process(es) {sorted(wanted - known)}; "
                                         f"choose from {sorted(known)}", param_hint="--only")
            specs = [s for s in specs if s.name.split("-")[0] in wanted]
        sup = Supervisor(specs)

        def ready() -> None:
            lines = [f"lightdome is up ({'hardware rig' if config else 'simulated dome, scene ' + scene})",
                     f"  dashboard   {opts.url(opts.web_port)}/",
                     f"  rig         {opts.url(opts.rig_port)}",
                     f"  jobs        {opts.url(opts.jobs_port)}",
                     f"  render      {opts.url(opts.render_port)}",
                     f"  broker      {redis_url or 'embedded (SQLite in ' + str(opts.run_dir) + ')'}",
                     f"  data        {data_dir.resolve()}",
                     f"  token       {opts.token}" + ("" if token else "  (fresh for this run; set LIGHTDOME_TOKEN to fix it)"),
                     "Press Ctrl-C to stop everything."]
            for line in lines:
                sup.log("up", line)

        raise typer.Exit(sup.run(on_ready=ready))
