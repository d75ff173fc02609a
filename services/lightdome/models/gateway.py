"""Answers of the web gateway's own endpoints that the dashboard reads (docs/dashboard.md); the gateway
keeps ``GatewayHealth``, ``GatewayConfig`` and its request bodies beside its code. The quality pictures'
data is the render service's (``lightdome.render.quality.QualityPictures``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class AuthCheck(BaseModel):
    """GET /api/auth/check: 200 when the bearer token is right, or when none is needed."""

    ok: Literal[True] = True
    token_required: bool
