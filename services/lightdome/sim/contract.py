"""Boundary contracts of this package, for ``lightdome schemas``: name -> "module:attribute"."""

MODELS: dict[str, str] = {
    "Scene": "lightdome.models.scene:Scene",
    "DomeSettings": "lightdome.sim.dome_world:DomeSettings",
    "DomeFrameMeta": "lightdome.sim.dome_world:FrameMeta",
    "DomeWorldStatus": "lightdome.sim.dome_world:WorldStatus",
    "DomeCameraFaults": "lightdome.sim.dome_world:CameraFaults",
    "TruthRequest": "lightdome.sim.dome_truth:TruthRequest",
    "ServoEmulatorControl": "lightdome.sim.servos.control:ControlRequest",
}
APPS: dict[str, str] = {"sim-dome": "lightdome.sim.dome:create_app"}
