"""``lightdome render`` (one-off render, or the service with ``--serve``) and ``lightdome evaluate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("render")
    def render_cmd(
        store: Path | None = typer.Argument(None, help="BTF store (<object>.zarr) for a one-off render"),
        request: Path | None = typer.Option(None, "--request", "-r",
                                            help="render request JSON (RenderRequest; '-' reads stdin)"),
        out: Path = typer.Option(Path("render.png"), "--output", "-o",
                                 help="output file; .png (8-bit), .exr or .npy (float32, linear)"),
        serve: bool = typer.Option(False, "--serve", help="run the render service instead of one render"),
        stores: Path = typer.Option(Path("stores"), "--stores", help="with --serve: directory of <id>.zarr"),
        host: str = typer.Option("127.0.0.1", "--host", help="with --serve: address to bind"),
        port: int = typer.Option(8003, "--port", help="with --serve: port"),
        max_concurrent: int = typer.Option(2, "--max-concurrent", help="with --serve: renders at once"),
        max_queue: int = typer.Option(4, "--max-queue", help="with --serve: waiting renders before 503"),
    ) -> None:
        """Render a BTF store, deformed, under any camera and lamps — once, or as the HTTP service.

        One-off:  lightdome render STORE --request REQ.json -o out.png

        Service:  lightdome render --serve --stores DIR [--host 127.0.0.1 --port 8003]
        (POST /v1/objects/{id}/renders, GET /v1/objects, GET /v1/objects/{id}, GET /healthz).
        Both use the same code path (lightdome.render.engine.render).
        """
        import os

        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        if serve:
            import uvicorn

            from lightdome.common.observability import setup_logging

            from .service import RenderSettings, create_app

            setup_logging("render")  # lightdome.* loggers as JSON lines on stderr

            settings = RenderSettings(stores_dir=str(stores), host=host, port=port,
                                      max_concurrent=max_concurrent, max_queue=max_queue)
            from lightdome.common.settings import KEEP_ALIVE_S
            uvicorn.run(create_app(settings), host=host, port=port, log_level="info", timeout_keep_alive=KEEP_ALIVE_S)
            return
        if store is None or request is None:
            raise typer.BadParameter("a one-off render needs STORE and --request (or use --serve)")
        from pydantic import ValidationError

        from lightdome.models.render_request import RenderRequest

        from . import output
        from .btfdata import NotABTFStore, load_btf
        from .engine import RenderInputError, render
        from .raster import shared_rasterizer

        text = sys.stdin.read() if str(request) == "-" else request.read_text()
        try:
            req = RenderRequest.model_validate_json(text)
        except ValidationError as exc:
            typer.echo(f"invalid request: {exc}", err=True)
            raise typer.Exit(2) from exc
        try:
            data = load_btf(store)
        except NotABTFStore as exc:
            typer.echo(str(exc), err=True)
            raise typer.Exit(2) from exc
        try:
            result = render(data, req, shared_rasterizer())
        except RenderInputError as exc:
            typer.echo(f"cannot render: {exc}", err=True)
            raise typer.Exit(2) from exc
        out.write_bytes(output.encode(result.image, output.format_from_path(str(out))))
        typer.echo(f"wrote {out} ({result.timings.get('total', 0) * 1000:.0f} ms)")

    @app.command("evaluate")
    def evaluate_cmd(
        store: Path = typer.Argument(..., help="BTF store (<object>.zarr)"),
        scene: str = typer.Option(..., "--scene", "-s", help="scene name or file the store was captured from"),
        as_json: bool = typer.Option(False, "--json", help="print the report as JSON"),
        size: int = typer.Option(384, "--size", min=16, max=2048, help="width and height of the images"),
        random: int = typer.Option(12, "--random", min=1, max=200,
                                   help="number of random held-out requests (cameras, 1–3 lamps, deformations)"),
        seed: int = typer.Option(0, "--seed", help="seed of the random requests (the same seed, the same set)"),
        fixed: bool = typer.Option(False, "--fixed", help="score the six fixed virtual dome poses instead "
                                                          "(one point lamp, bend 60° + twist 90°)"),
        truth: str = typer.Option("raycast", "--truth", help="truth renderer of the scene: raycast (the "
                                                             "simulator's) or mitsuba (Mitsuba 3)"),
        methods: str = typer.Option("full,phong,nearest", "--methods",
                                    help="comma-separated: full (the service's default), phong (model "
                                         "only), nearest (nearest captured sample)"),
        out_dir: Path | None = typer.Option(None, "--images", help="write render, truth and error-map PNGs "
                                                                     "and cases.csv here"),
        per_case: bool = typer.Option(False, "--per-case", help="also print the per-case table"),
    ) -> None:
        """Score renders of never-captured requests against the simulated world's truth.

        The headline is object-pixel PSNR: over the pixels where the render or the truth shows the
        object. SSIM is over the object's bounding box; whole-frame PSNR (background included) is the
        secondary column. Means are printed per method, undeformed and deformed; each case's coverage gap
        (angle from its view and lamps to the nearest captured direction) is in --per-case and --json.

        Example: lightdome evaluate can.zarr --scene can --random 12 --seed 0 --size 384 --images eval/
        """
        import os

        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from .evaluate import METHODS, evaluate, fixed_cases, format_report

        chosen = [m.strip() for m in methods.split(",") if m.strip()]
        unknown = [m for m in chosen if m not in METHODS]
        if unknown or not chosen:
            raise typer.BadParameter(f"unknown method(s) {unknown}; choose from {', '.join(METHODS)}",
                                     param_hint="--methods")
        if truth not in ("raycast", "mitsuba"):
            raise typer.BadParameter("choose raycast or mitsuba", param_hint="--truth")
        from .btfdata import NotABTFStore

        try:
            cases = None
            if fixed:
                from lightdome.models.truth import require_truth

                cases = fixed_cases(require_truth().scene(scene))
            report = evaluate(str(store), scene, size=size, cases=cases, n_random=random, seed=seed,
                              images_dir=str(out_dir) if out_dir else None,
                              methods={m: METHODS[m] for m in chosen}, truth=truth)
        except (NotABTFStore, ValueError, FileNotFoundError, ImportError) as exc:
            typer.echo(f"cannot evaluate: {exc}", err=True)
            raise typer.Exit(2) from exc
        typer.echo(json.dumps(report, indent=2) if as_json else format_report(report, per_case=per_case))
