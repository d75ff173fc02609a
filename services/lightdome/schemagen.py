"""``lightdome schemas``: JSON Schema of every boundary model and the OpenAPI document of every service.

Each package lists its contracts in ``lightdome.<package>.contract``:
``MODELS = {"SchemaName": "module:Class"}`` and ``APPS = {"service": "module:factory"}`` where the factory
builds the FastAPI app from default settings without touching hardware.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import typer

CONTRACT_MODULES = (
    "lightdome.sim.contract",
    "lightdome.rig.contract",
    "lightdome.pipeline.contract",
    "lightdome.render.contract",
    "lightdome.web.contract",
)

DEFAULT_DIR = Path(__file__).resolve().parents[2] / "schemas"


def _load(ref: str):
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


def render_all() -> dict[str, str]:
    """File name -> JSON text for every schema and OpenAPI document."""
    out: dict[str, str] = {}
    for cm in CONTRACT_MODULES:
        contract = importlib.import_module(cm)
        for name, ref in getattr(contract, "MODELS", {}).items():
            out[f"{name}.schema.json"] = json.dumps(_load(ref).model_json_schema(), indent=2, sort_keys=True)
        for name, ref in getattr(contract, "APPS", {}).items():
            out[f"openapi-{name}.json"] = json.dumps(_load(ref)().openapi(), indent=2, sort_keys=True)
    return {k: v + "\n" for k, v in out.items()}


def write_all(directory: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    docs = render_all()
    for stale in directory.glob("*.json"):
        if stale.name not in docs:
            stale.unlink()
    paths = []
    for name, text in sorted(docs.items()):
        p = directory / name
        p.write_text(text)
        paths.append(p)
    return paths


def stale_files(directory: Path) -> list[str]:
    """Names of files under ``directory`` that differ from what ``lightdome schemas`` would write."""
    docs = render_all()
    bad = [n for n, t in docs.items() if not (directory / n).exists() or (directory / n).read_text() != t]
    bad += [p.name for p in directory.glob("*.json") if p.name not in docs]
    return sorted(bad)


def register(app: typer.Typer) -> None:
    @app.command("schemas")
    def schemas_cmd(
        out: Path = typer.Option(DEFAULT_DIR, "--out", help="directory to write the JSON files to"),
        check: bool = typer.Option(False, "--check", help="only check that the files are up to date"),
    ) -> None:
        """Write the JSON Schema of every boundary model and each service's OpenAPI document."""
        if check:
            bad = stale_files(out)
            if bad:
                typer.echo("stale schema files (run `lightdome schemas`): " + ", ".join(bad), err=True)
                raise typer.Exit(1)
            typer.echo("schemas are up to date")
            return
        for p in write_all(out):
            typer.echo(str(p))
