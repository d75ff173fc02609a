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
            uvicorn.run(create_app(settings), host=host, port=port, log_level="info")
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
        size: int = typer.Option(128, "--size", help="width and height of the evaluation images"),
        views: int = typer.Option(6, "--views", help="held-out views per case (at most 6)"),
        out_dir: Path | None = typer.Option(None, "--images", help="also write render/truth PNGs here"),
        random: int = typer.Option(0, "--random", min=0, max=100,
                                   help="score N random held-out poses instead of the fixed ones (α any, β "
                                        "0–60°, λ 25–65°)"),
        seed: int = typer.Option(42, "--seed", help="seed of --random"),
    ) -> None:
        """Score renders of held-out views, lamps and deformations against the simulator's truth.

        Reports PSNR and SSIM (skimage.metrics, on the 8-bit images, whole frame) for the full model,
        Phong alone and nearest-sample lookup, undeformed and deformed.
        """
        import os

        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from .evaluate import evaluate, format_report, random_cases

        report = evaluate(str(store), scene, size=size, n_views=views,
                          images_dir=str(out_dir) if out_dir else None,
                          cases=random_cases(random, seed) if random else None)
        typer.echo(json.dumps(report, indent=2) if as_json else format_report(report))
