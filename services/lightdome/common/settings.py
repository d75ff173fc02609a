"""Settings every service shares. Each service extends :class:`ServiceSettings`."""

from __future__ import annotations

import os

from pydantic import BaseModel, Field

# uvicorn's keep-alive for every service: longer than any dashboard poll (5 s) and than the gateway's own idle
# expiry (15 s), so a kept-alive connection is not closed by the server just as a request goes out on it.
KEEP_ALIVE_S = 30


def default_token() -> str | None:
    return os.environ.get("LIGHTDOME_TOKEN")


def default_allowed_hosts() -> list[str]:
    return [h.strip() for h in os.environ.get("LIGHTDOME_ALLOWED_HOSTS", "").split(",") if h.strip()]


class ServiceSettings(BaseModel):
    host: str = Field("127.0.0.1", description="address to bind; 127.0.0.1 unless told otherwise")
    port: int = Field(8000, ge=0, le=65535)
    token: str | None = Field(default_factory=default_token,
                              description="bearer token for actions that move hardware or change data "
                                          "(env LIGHTDOME_TOKEN)")
    max_body_bytes: int = Field(16 * 1024 * 1024, gt=0)
    allowed_hosts: list[str] = Field(default_factory=default_allowed_hosts,
                                     description="Host header names answered besides 127.0.0.1, localhost, ::1 "
                                                 "and the bind host; '*' for any (env LIGHTDOME_ALLOWED_HOSTS, "
                                                 "comma-separated)")

    def allowed_host_names(self) -> frozenset[str]:
        """Every Host name this service answers (the rest get 400: DNS rebinding)."""
        from lightdome.common.security import allowed_host_names

        return allowed_host_names(self.host, self.allowed_hosts)
