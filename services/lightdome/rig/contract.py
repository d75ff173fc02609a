"""Boundary contracts of this package, for ``lightdome schemas``: name -> "module:attribute"."""

MODELS: dict[str, str] = {
    "RigConfig": "lightdome.models.rig_config:RigConfig",
    "CapturePlan": "lightdome.models.plan:CapturePlan",
    "PlanEstimate": "lightdome.models.plan:PlanEstimate",
    "StartSession": "lightdome.models.session:StartSession",
    "SessionInfo": "lightdome.models.session:SessionInfo",
    "ServoInfo": "lightdome.models.session:ServoInfo",
    "JogRequest": "lightdome.models.session:JogRequest",
    "StatusResponse": "lightdome.models.session:StatusResponse",
    "RigEvent": "lightdome.models.session:Event",
    "TimeScaleRequest": "lightdome.models.dome:TimeScaleRequest",
}
APPS: dict[str, str] = {"rig": "lightdome.rig.app:create_app"}
