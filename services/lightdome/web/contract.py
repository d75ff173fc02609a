"""Boundary contracts of this package, for ``lightdome schemas``: name -> "module:attribute"."""

MODELS: dict[str, str] = {
    "ProcessRequest": "lightdome.web.process:ProcessRequest",
    "GatewayHealth": "lightdome.web.gateway:GatewayHealth",
    "GatewayConfig": "lightdome.web.gateway:GatewayConfig",
}
APPS: dict[str, str] = {"web": "lightdome.web.gateway:create_app"}
