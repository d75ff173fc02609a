"""Commands of the pipeline: ``worker``, ``process``, ``report``, ``jobs-api``.

Heavy imports (Celery, Open3D, zarr) stay inside the command bodies so ``lightdome --help`` is fast.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import typer

_CONN_HELP = "Redis URL for broker, results and job board (default: env LIGHTDOME_REDIS_URL; none: embedded SQLite)"
_S3_HELP = ("S3-compatible endpoint for s3:// stores and scans, e.g. http://minio:9000 (default: env "
            "FSSPEC_S3_ENDPOINT_URL, else AWS); credentials from env AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY")


def use_s3_endpoint(url: str) -> None:
    """Point every ``s3://`` URL this process (and the worker's forked pool) opens at ``url``: fsspec's
    configuration, and ``FSSPEC_S3_ENDPOINT_URL`` for processes it starts."""
    import fsspec.config

    os.environ["FSSPEC_S3_ENDPOINT_URL"] = url
    fsspec.config.conf.setdefault("s3", {})["endpoint_url"] = url


NO_WORKER_HINT_S = 20.0  # a job still queued this long gets one hint on how to start a worker


def no_worker_hint(job_id: str, settings, redis_given: bool) -> str:
    """What to do when no worker takes the job: the broker it waits on and the worker command for it."""
    if settings.redis_url is None:
        where = f"the embedded SQLite broker in {settings.data_dir} (no --redis and no LIGHTDOME_REDIS_URL)"
        worker = f"lightdome worker --prefix {settings.prefix} --data-dir {settings.data_dir}"
    else:
        from urllib.parse import urlsplit

        u = urlsplit(settings.redis_url)
        shown = u._replace(netloc=u.hostname + (f":{u.port}" if u.port else "")).geturl() if u.hostname else "Redis"
        where = f"Redis at {shown}" + ("" if redis_given else " (LIGHTDOME_REDIS_URL)")
        worker = f"lightdome worker --redis URL --prefix {settings.prefix}"
    return (f"job {job_id} is still queued after {NO_WORKER_HINT_S:.0f} s on {where}: is a worker running on "
            f"that broker and queue ({settings.queue})? Start one with `{worker}`, or run with --eager.")


def _settings(redis: str | None, broker: str | None, prefix: str | None, data_dir: str | None = None,
              visibility_timeout: float | None = None):
    from lightdome.pipeline.settings import PipelineSettings

    kw = {}
    if redis:
        kw["redis_url"] = redis
    if broker:
        kw["broker_url"] = broker
    if prefix:
        kw["prefix"] = prefix
    if data_dir:
        kw["data_dir"] = data_dir
    if visibility_timeout:
        kw["visibility_timeout_s"] = visibility_timeout
    return PipelineSettings(**kw)


def register(app: typer.Typer) -> None:
    @app.command("worker")
    def worker_cmd(
        concurrency: int = typer.Option(1, "--concurrency", "-c", min=1, help="worker processes"),
        queues: str | None = typer.Option(None, "--queues", "-Q", help="comma-separated queues (default: the "
                                                                      "pipeline queue of --prefix)"),
        broker: str | None = typer.Option(None, "--broker", help="Celery broker URL (overrides --redis)"),
        redis: str | None = typer.Option(None, "--redis", help=_CONN_HELP),
        prefix: str | None = typer.Option(None, "--prefix", help="queue / key prefix (env LIGHTDOME_PREFIX)"),
        data_dir: str | None = typer.Option(None, "--data-dir", help="embedded broker directory"),
        visibility_timeout: float | None = typer.Option(None, "--visibility-timeout",
                                                        help="seconds before a dead worker's task is redelivered"),
        loglevel: str = typer.Option("INFO", "--loglevel", help="Celery log level"),
        hostname: str | None = typer.Option(None, "--hostname", "-n", help="worker node name"),
        s3_endpoint: str | None = typer.Option(None, "--s3-endpoint", help=_S3_HELP),
    ) -> None:
        """Start a Celery worker for processing jobs (on this machine or any other that reaches Redis and
        the stores: `lightdome worker --redis redis://HOST:6379/0`)."""
        # one BLAS/OpenMP thread per process: workers scale by processes, and results stay bit-identical
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        if s3_endpoint:
            use_s3_endpoint(s3_endpoint)
        from lightdome.pipeline.tasks import make_celery

        s = _settings(redis, broker, prefix, data_dir, visibility_timeout)
        capp = make_celery(s)
        argv = ["worker", f"--concurrency={concurrency}", f"--loglevel={loglevel}",
                f"--queues={queues or s.queue}", "--pool=prefork", "--without-gossip", "--without-mingle"]
        if hostname:
            argv.append(f"--hostname={hostname}")
        capp.worker_main(argv=argv)

    @app.command("process")
    def process_cmd(
        capture: str = typer.Argument(..., help="capture store (zarr), opened read-only"),
        scan: str | None = typer.Option(None, "--scan", help="range scan mesh (PLY); default: the scan the "
                                       "capture session took, read from the capture store"),
        out: str = typer.Option(..., "--out", help="BTF store to write (zarr)"),
        eager: bool = typer.Option(False, "--eager", help="run every stage in this process (no broker)"),
        broker: str | None = typer.Option(None, "--broker", help="Celery broker URL"),
        redis: str | None = typer.Option(None, "--redis", help=_CONN_HELP),
        prefix: str | None = typer.Option(None, "--prefix", help="queue / key prefix"),
        params: str | None = typer.Option(None, "--params", help="PipelineParams as JSON, e.g. "
                                                                 "'{\"n_patches\": 1764}'"),
        n_patches: int | None = typer.Option(None, "--n-patches", min=1, max=20000,
                                             help="number of patches (default: chosen from the capture: "
                                                  "texels √2 finer than the camera's pixels on the object)"),
        timeout: float = typer.Option(3600, "--timeout", help="give up following the job after this (s)"),
        replace: bool = typer.Option(False, "--replace", help="replace the BTF store already at --out (the "
                                                              "old one stays until the new one is complete)"),
    ) -> None:
        """Turn a capture and a scan into a BTF store, following the job with a progress bar.

        The store is written beside --out (<out>.partial-<job>) and renamed to --out only when the job
        succeeded; an existing store at --out is replaced only with --replace, a capture store never."""
        import uuid

        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        from lightdome.models.jobs import JobRequest, PipelineParams
        from lightdome.pipeline import stages
        from lightdome.stores.damage import DamagedStore

        def absolute(path: str) -> str:  # workers do not share this shell's working directory
            return path if "://" in path else str(Path(path).resolve())

        capture, out = absolute(capture), absolute(out)
        _check_out(capture, out, replace)
        if scan is None:
            _check_capture_scan(capture)
        else:
            scan = absolute(scan)
        p = json.loads(params) if params else {}
        if n_patches:
            p["n_patches"] = n_patches
        try:
            req = JobRequest(capture=capture, scan=scan, out=out, replace=replace, params=PipelineParams(**p))
        except Exception as exc:
            typer.echo(f"bad parameters: {exc}", err=True)
            raise typer.Exit(2) from exc
        from lightdome.pipeline import sizing

        try:
            spec = sizing.resolve(req.model_dump())
        except (stages.JobInputError, DamagedStore) as exc:
            typer.echo(f"job failed: {exc}", err=True)
            raise typer.Exit(1) from exc
        typer.echo(f"{spec['params']['n_patches']} patches of {spec['params']['patch_size']}² texels"
                   + (" (chosen from the capture's camera; --n-patches to set)" if not p.get("n_patches") else "")
                   + f", {stages.n_blocks_of(spec['params'])} blocks of {spec['params']['block_size']}")
        cols = (TextColumn("{task.description:<28}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                TimeRemainingColumn())
        if eager:
            from lightdome.pipeline.board import percent_for

            with Progress(*cols) as bar:
                t = bar.add_task("prepare", total=100)
                nb = stages.n_blocks_of(spec["params"])
                done = {"blocks": 0}

                def cb(stage, frac, msg=""):
                    if stage == "blocks":
                        done["blocks"] += 1
                    bar.update(t, description=stage, completed=percent_for(stage, done["blocks"], nb, "running"))
                work_spec = stages.with_work_path(spec, f"eager-{uuid.uuid4().hex[:8]}")
                try:
                    rep = stages.run_inline(work_spec, cb)
                except (stages.JobInputError, DamagedStore) as exc:
                    bar.stop()
                    typer.echo(f"job failed: {exc} (partial store {work_spec['work']} marked failed; "
                               f"{out} untouched)", err=True)
                    raise typer.Exit(1) from exc
                bar.update(t, description="done", completed=100)
            typer.echo(json.dumps(rep["images_per_patch"]))
            return
        from lightdome.pipeline.board import TERMINAL, open_board
        from lightdome.pipeline.tasks import make_celery, submit

        s = _settings(redis, broker, prefix)
        capp = make_celery(s)
        board = open_board(s.board_url, s.prefix)
        job_id = submit(capp, board, spec)
        typer.echo(f"job {job_id} on queue {s.queue}")
        deadline = time.monotonic() + timeout
        hint_at = time.monotonic() + NO_WORKER_HINT_S
        with Progress(*cols) as bar:
            t = bar.add_task("queued", total=100)
            while True:
                rec = board.get(job_id)
                bar.update(t, description=f"{rec['state']}: {rec['stage'] or ''}", completed=rec["percent"])
                if rec["state"] in TERMINAL:
                    break
                if rec["state"] == "queued" and hint_at and time.monotonic() > hint_at:
                    hint_at = None  # once: a busy queue may simply be slow
                    bar.console.print(no_worker_hint(job_id, s, redis is not None), style="yellow")
                if time.monotonic() > deadline:
                    typer.echo("timed out following the job (it goes on)", err=True)
                    raise typer.Exit(3)
                time.sleep(0.3)
        if rec["state"] != "succeeded":
            typer.echo(f"job {job_id} {rec['state']}: {rec['error']}", err=True)
            raise typer.Exit(1)
        typer.echo(f"job {job_id} succeeded: {out}")

    @app.command("report")
    def report_cmd(
        store: str = typer.Argument(..., help="BTF store"),
        as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
    ) -> None:
        """Print the quality report of a BTF store."""
        from lightdome.stores.btf import BTFStore, NotABTFStore

        try:
            st = BTFStore.open(store)
        except NotABTFStore as exc:
            typer.echo(str(exc), err=True)
            raise typer.Exit(1) from exc
        q = st.quality
        if not q:
            typer.echo(f"{store} has no quality report (status {st.attrs.get('status')})", err=True)
            raise typer.Exit(1)
        if as_json:
            typer.echo(json.dumps(q, indent=2))
            return
        ipp = q["images_per_patch"]
        typer.echo("images per patch  fit {fit:.2f}  pca {pca:.2f}  total {total:.2f}  no_clamp {no_clamp:.2f}  "
                   "pca_only {pca_only:.2f}".format(**ipp))
        typer.echo(f"compression ratio {q['compression_ratio']:.2f}   rms error {q['rms_error']:.2f}")
        typer.echo(f"alignment {q['alignment']}")
        typer.echo(f"silhouette IoU {q['silhouette_iou']}  hull IoU {q['hull_iou']}")
        typer.echo(f"timings (s) {q['timings_s']}")

    @app.command("jobs-api")
    def jobs_api_cmd(
        host: str = typer.Option("127.0.0.1", "--host", help="address to bind"),
        port: int = typer.Option(8030, "--port", help="port"),
        redis: str | None = typer.Option(None, "--redis", help=_CONN_HELP),
        broker: str | None = typer.Option(None, "--broker", help="Celery broker URL"),
        prefix: str | None = typer.Option(None, "--prefix", help="queue / key prefix"),
        data_root: str | None = typer.Option(None, "--data-root", help="accept only paths under this folder"),
        objects_dir: str | None = typer.Option(None, "--objects-dir", help="a job's out must lie in this folder"),
        captures_dir: str | None = typer.Option(None, "--captures-dir",
                                                help="a job's out may never lie in this folder"),
        s3_endpoint: str | None = typer.Option(None, "--s3-endpoint", help=_S3_HELP),
    ) -> None:
        """Serve the job API (submit, list, status, cancel, retry, SSE events) over HTTP."""
        import uvicorn

        from lightdome.common.observability import setup_logging
        from lightdome.pipeline.api import create_app

        setup_logging("pipeline")  # lightdome.* loggers as JSON lines on stderr
        if s3_endpoint:
            use_s3_endpoint(s3_endpoint)

        update = {"host": host, "port": port}
        for key, value in (("data_root", data_root), ("objects_dir", objects_dir), ("captures_dir", captures_dir)):
            if value:
                update[key] = str(Path(value).resolve())
        s = _settings(redis, broker, prefix).model_copy(update=update)
        from lightdome.common.settings import KEEP_ALIVE_S

        uvicorn.run(create_app(s), host=host, port=port, timeout_keep_alive=KEEP_ALIVE_S)


def _check_out(capture: str, out: str, replace: bool) -> None:
    """Exit 2 with one line when --out is a capture store, the capture itself, or an existing store
    without --replace (nothing has been written yet)."""
    from lightdome.pipeline.stages import is_capture_store

    if "://" in out:  # object storage: what can be read there
        from lightdome.stores.capture import store_kind

        kind = store_kind(out)
        if kind == "capture":
            typer.echo(f"--out {out} is a capture store; captures are never overwritten", err=True)
            raise typer.Exit(2)
        if kind == "store" and not replace:
            typer.echo(f"--out {out} already holds a store; pass --replace to replace it (the old store "
                       "stays until the new one is complete)", err=True)
            raise typer.Exit(2)
        return
    o = Path(out)
    if "://" not in capture and (o == Path(capture) or o.is_relative_to(capture) or Path(capture).is_relative_to(o)):
        typer.echo(f"--out {out} is, contains or lies inside the capture store", err=True)
        raise typer.Exit(2)
    if is_capture_store(o):
        typer.echo(f"--out {out} is (or lies inside) a capture store; captures are never overwritten", err=True)
        raise typer.Exit(2)
    if o.exists() or o.is_symlink():
        if not (o / "zarr.json").is_file():
            typer.echo(f"--out {out} exists and is not a zarr store; it is never replaced", err=True)
            raise typer.Exit(2)
        if not replace:
            typer.echo(f"--out {out} already holds a store; pass --replace to replace it (the old store "
                       "stays until the new one is complete)", err=True)
            raise typer.Exit(2)


def _check_capture_scan(capture: str) -> None:
    """Without --scan the job takes the capture's own range scan: exit 2 where the capture holds none."""
    from lightdome.pipeline import stages
    from lightdome.stores.damage import DamagedStore

    try:
        has_scan = stages.open_capture(capture).has_scan()
    except (stages.JobInputError, DamagedStore) as exc:
        typer.echo(f"job failed: {exc}", err=True)
        raise typer.Exit(1) from exc
    if not has_scan:
        typer.echo(f"capture {capture!r} holds no range scan; pass --scan SCAN.ply", err=True)
        raise typer.Exit(2)
    typer.echo("scan: the capture's own (read from the capture store)")
