"""Settings of the web gateway: where the backends are, where the dashboard's files are."""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from pydantic import Field, field_validator

from lightdome.common.settings import ServiceSettings


def dashboard_dir() -> Path:
    """The dashboard's static files: package data ``lightdome/web/dashboard/``, found the same way in a
    checkout, an editable and a non-editable install. In the repository that folder is a link to the
    top-level ``web/`` (the dashboard's source); a wheel holds the files themselves (pyproject.toml,
    package-data). LIGHTDOME_WEB_STATIC or ``--static-dir`` point the gateway elsewhere."""
    return Path(str(resources.files("lightdome.web").joinpath("dashboard")))


# Backends the gateway fronts: /api/<name>/<path> -> <url>/<path>; the simulated dome in simulated mode only
# (its ground truth for the dashboard, POST /api/dome/v1/truth).
BACKENDS = ("rig", "jobs", "render", "dome")
SIM_ONLY_BACKENDS = ("dome",)


def _env_url(name: str) -> str | None:
    return os.environ.get(f"LIGHTDOME_{name.upper()}_URL") or None


class GatewaySettings(ServiceSettings):
    """Configuration of ``lightdome web``. Backend URLs left unset answer 503 "not configured"."""

    port: int = Field(8080, ge=0, le=65535)
    rig_url: str | None = Field(default_factory=lambda: _env_url("rig"),
                                description="rig service base URL (env LIGHTDOME_RIG_URL)")
    jobs_url: str | None = Field(default_factory=lambda: _env_url("jobs"),
                                 description="job API base URL (env LIGHTDOME_JOBS_URL)")
    render_url: str | None = Field(default_factory=lambda: _env_url("render"),
                                   description="render service base URL (env LIGHTDOME_RENDER_URL)")
    static_dir: Path = Field(default_factory=lambda: Path(os.environ.get("LIGHTDOME_WEB_STATIC") or dashboard_dir()),
                             description="the dashboard's files (env LIGHTDOME_WEB_STATIC); default: the package's")
    mode: str = Field(default_factory=lambda: os.environ.get("LIGHTDOME_MODE", "sim"),
                      description="'sim' (simulated dome: ground truth is offered) or 'hardware'")
    scene: str | None = Field(default_factory=lambda: os.environ.get("LIGHTDOME_SCENE") or None,
                              description="scene of the simulated dome (the dashboard shows it)")
    dome_url: str | None = Field(default_factory=lambda: _env_url("dome"),
                                 description="simulated dome base URL (env LIGHTDOME_DOME_URL): proxied as "
                                             "/api/dome/ in simulated mode (ground truth), and watched")
    captures_dir: Path | None = Field(None, description="where the rig writes capture stores (for /api/process)")
    objects_dir: Path | None = Field(None, description="where processing jobs write BTF stores (for /api/process)")
    connect_timeout_s: float = Field(3.0, gt=0)
    read_timeout_s: float = Field(120.0, gt=0, description="for ordinary requests; SSE streams have none")
    health_timeout_s: float = Field(2.0, gt=0)

    @field_validator("rig_url", "jobs_url", "render_url", "dome_url")
    @classmethod
    def _http_url(cls, v: str | None) -> str | None:
        if v is None or v == "":
            return None
        if not v.startswith(("http://", "https://")):
            raise ValueError(f"backend URL {v!r} must start with http:// or https://")
        return v.rstrip("/")

    @field_validator("mode")
    @classmethod
    def _mode(cls, v: str) -> str:
        if v not in ("sim", "hardware"):
            raise ValueError(f"mode must be 'sim' or 'hardware', not {v!r}")
        return v

    def backend_urls(self) -> dict[str, str | None]:
        """Backend name -> base URL (None: not configured) of every backend this gateway fronts: the
        simulated dome only in simulated mode."""
        urls = {"rig": self.rig_url, "jobs": self.jobs_url, "render": self.render_url}
        if self.mode == "sim":
            urls["dome"] = self.dome_url
        return urls
