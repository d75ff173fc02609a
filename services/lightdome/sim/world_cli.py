"""Commands under ``lightdome sim``: scenes, truth, scan, direct-capture, dome (the simulated world).

Heavy imports (Open3D, FastAPI, uvicorn) stay inside the command bodies so ``lightdome --help`` is fast.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _scene(name: str, width: int | None = None, height: int | None = None):
    from lightdome.sim.scenes import load_scene

    try:
        s = load_scene(name)
    except Exception as exc:  # pydantic ValidationError or ValueError: say what is wrong
        _fail(str(exc))
    if width or height:
        s = s.with_resolution(width or s.camera.width, height or s.camera.height)
    return s


def _renderer(scene, kind: str):
    from lightdome.sim.truth import new_renderer

    try:
        return new_renderer(scene, kind)
    except (ValueError, RuntimeError) as exc:  # unknown kind, Mitsuba missing, non-square pixels
        _fail(str(exc))


def _check_renderer(kind: str) -> None:
    from lightdome.sim.truth import RENDERERS

    if kind not in RENDERERS:
        _fail(f"unknown renderer {kind!r}: use one of {', '.join(RENDERERS)}")
    if kind == "mitsuba":
        from lightdome.sim.mitsuba_truth import MitsubaUnavailable, _mitsuba

        try:
            _mitsuba()
        except MitsubaUnavailable as exc:
            _fail(str(exc))


def _write_image(path: Path, linear, image) -> None:
    import numpy as np

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".npy":
        np.save(path, linear.astype(np.float32))
        return
    import cv2

    if not cv2.imwrite(str(path), np.concatenate([image[..., 2::-1], image[..., 3:]], -1)):  # RGB(A) → BGR(A)
        _fail(f"cannot write image {str(path)!r} (use .png, .jpg, .tif or .npy)")


def register(sim_app: typer.Typer) -> None:
    @sim_app.command("scenes")
    def scenes_cmd(show: str = typer.Option(None, "--show", help="Print this scene (name or file) as YAML."),
                   as_json: bool = typer.Option(False, "--json", help="Print JSON instead.")) -> None:
        """List the built-in scenes (cloth, can, dog), or print one to start a scene file of your own."""
        from lightdome.sim.scenes import list_scenes

        if show:
            data = _scene(show).model_dump(mode="json", exclude={"base_dir"})
            if as_json:
                typer.echo(json.dumps(data, indent=2))
            else:
                import yaml

                typer.echo(yaml.safe_dump(data, sort_keys=False))
            return
        rows = list_scenes()
        if as_json:
            typer.echo(json.dumps([{"name": n, "description": d} for n, d in rows], indent=2))
            return
        for name, desc in rows:
            typer.echo(f"{name:8s} {desc}")

    @sim_app.command("truth")
    def truth_cmd(
        scene: str = typer.Option(..., "--scene", help="Built-in scene name or scene file (YAML/JSON)."),
        request: Path = typer.Option(None, "--request", help="RenderRequest JSON (camera, lights, deformation)."),
        pose: str = typer.Option(None, "--pose", help="Render the dome at 'α,β,γ,λ' (degrees) instead."),
        out: Path = typer.Option(..., "-o", "--out", help="Output image: .png (8-bit) or .npy (float, "
                                                           "8-bit units, unclipped)."),
        width: int = typer.Option(None, "--width", help="Dome image width (with --pose)."),
        height: int = typer.Option(None, "--height", help="Dome image height (with --pose)."),
        no_object: bool = typer.Option(False, "--no-object", help="With --pose: a background plate."),
        renderer: str = typer.Option("raycast", "--renderer", help="raycast (Open3D ray caster) or mitsuba "
                                                                   "(Mitsuba 3, lightdome.sim.mitsuba_truth)."),
        supersample: int = typer.Option(4, "--supersample", min=1, max=8,
                                        help="With --request: rays per pixel side (the pixel's mean over "
                                             "k×k rays; 1: a point sample at the centre)."),
        alpha: bool = typer.Option(False, "--alpha", help="PNG with an alpha channel: 255 on object pixels "
                                                          "(labels 1), 0 elsewhere (.npy: a fourth channel 1/0)."),
    ) -> None:
        """Render the exact ground-truth image of a scene for a render request or a dome pose."""
        from lightdome.models.render_request import RenderRequest

        s = _scene(scene, width, height)
        if (request is None) == (pose is None):
            _fail("give exactly one of --request REQ.json or --pose α,β,γ,λ")
        angles = None
        if pose is not None:
            try:
                angles = [float(x) for x in pose.replace(" ", ",").split(",") if x]
            except ValueError:
                angles = []
            if len(angles) != 4:
                _fail(f"--pose needs four angles 'α,β,γ,λ' in degrees, got {pose!r}")
        r = _renderer(s, renderer)
        if angles is not None:
            img = r.render_pose(*angles, object_present=not no_object)
        else:
            try:
                req = RenderRequest.model_validate_json(request.read_text())
            except OSError as exc:
                _fail(f"cannot read {str(request)!r}: {exc}")
            except ValueError as exc:
                _fail(f"invalid render request {str(request)!r}: {exc}")
            try:
                img = r.render_request(req, supersample=supersample)
            except ValueError as exc:
                _fail(str(exc))
        linear, image = img.linear, img.image
        if alpha:  # coverage for an object-pixel comparison (the render service's ?alpha=true)
            import numpy as np

            obj = (img.labels == 1)[..., None]
            linear = np.concatenate([linear, obj.astype(np.float32)], -1)
            image = np.concatenate([image, np.where(obj, 255, 0).astype(np.uint8)], -1)
        _write_image(out, linear, image)
        typer.echo(json.dumps({"out": str(out), "width": int(img.image.shape[1]),
                               "height": int(img.image.shape[0]),
                               "object_pixels": int((img.labels == 1).sum())}))

    @sim_app.command("scan")
    def scan_cmd(scene: str = typer.Option(..., "--scene", help="Built-in scene name or scene file."),
                 out: Path = typer.Option(..., "--out", "-o", help="Output PLY path."),
                 seed: int = typer.Option(None, "--seed", help="Noise seed (default: the scene's).")) -> None:
        """Simulate the range scanner: the true shape with noise and the scene's misalignment (PLY),
        and the true transform beside it (<OUT stem>.truth.json) for scoring."""
        from lightdome.sim.scan import write_scan

        ply, truth = write_scan(_scene(scene), out, seed)
        typer.echo(json.dumps({"ply": str(ply), "truth": str(truth)}))

    @sim_app.command("direct-capture")
    def direct_capture_cmd(
        scene: str = typer.Option(..., "--scene", help="Built-in scene name or scene file."),
        out: str = typer.Option(..., "--out", "-o", help="New capture store path/URL (<session>.zarr)."),
        poses: Path = typer.Option(None, "--poses", help="JSON list of [α, β, γ, λ] (default: a ring of "
                                                           "12 α at β=0, λ=30)."),
        backgrounds: str = typer.Option("0,30", "--backgrounds", help="Comma-separated λ of the plates."),
        width: int = typer.Option(None, "--width"),
        height: int = typer.Option(None, "--height"),
        no_noise: bool = typer.Option(False, "--no-noise", help="Noise-free images."),
        seed: int = typer.Option(0, "--seed"),
        renderer: str = typer.Option("raycast", "--renderer", help="raycast or mitsuba."),
    ) -> None:
        """Render a capture store straight from the truth renderer at exact poses (no servos)."""
        from lightdome.sim.direct_capture import write_capture

        p = json.loads(poses.read_text()) if poses else [[a, 0.0, 0.0, 30.0] for a in range(0, 360, 30)]
        lams = [float(x) for x in backgrounds.split(",") if x.strip()]
        try:
            store = write_capture(_scene(scene), p, out, backgrounds_lambda=lams, width=width, height=height,
                                  noise=not no_noise, seed=seed, renderer=renderer)
        except (ValueError, FileExistsError, RuntimeError) as exc:
            _fail(str(exc))
        typer.echo(json.dumps({"store": out, "frames": store.n_frames}))

    @sim_app.command("dome")
    def dome_cmd(
        scene: str = typer.Option("can", "--scene", help="Built-in scene name or scene file."),
        config: Path = typer.Option(None, "--config", help="Rig configuration (axes, ticks ↔ degrees)."),
        link: str = typer.Option(None, "--link", help="Path of the servo emulator's pty link (default: the "
                                                      "config's serial.port, else /tmp/lightdome-servos)."),
        host: str = typer.Option("127.0.0.1", "--host", help="Address to bind the HTTP server."),
        port: int = typer.Option(None, "--port", help="HTTP port, 0: any free one (see --ready-file) "
                                                      "(default: the port of the config's camera.url, else 8765)."),
        time_scale: float = typer.Option(None, "--time-scale", help="Virtual time per real time, 0: instant "
                                                                    "(default: the config's time_scale, else 1)."),
        width: int = typer.Option(None, "--width", help="Override the scene camera's width."),
        height: int = typer.Option(None, "--height", help="Override the scene camera's height."),
        seed: int = typer.Option(None, "--seed", help="Camera noise seed."),
        renderer: str = typer.Option("raycast", "--renderer", help="The camera's renderer: raycast or mitsuba."),
        ready_file: str = typer.Option(None, "--ready-file", help="Write {url, link, control} JSON here "
                                                                  "once serving."),
    ) -> None:
        """Run the simulated dome: servo emulator on LINK plus the camera and scanner over HTTP.

        The camera renders at the servos' present positions. Token for world/fault/exposure changes:
        env LIGHTDOME_TOKEN. Stops on SIGINT/SIGTERM and removes the link.
        """
        from urllib.parse import urlparse

        from lightdome.models.rig_config import RigConfig
        from lightdome.sim.dome import run_dome
        from lightdome.sim.dome_world import DomeSettings

        _scene(scene)  # fail early on a bad scene
        _check_renderer(renderer)
        rig = None
        if config is not None:
            try:
                rig = RigConfig.load(config)
            except (OSError, ValueError) as exc:
                _fail(f"cannot use rig configuration {str(config)!r}: {exc}")
        if link is None:
            link = rig.serial.port if rig else "/tmp/lightdome-servos"
        if port is None:
            port = (urlparse(rig.camera.url).port if rig and rig.camera.kind == "sim" else None) or 8765
        if time_scale is None:
            time_scale = rig.time_scale if rig else 1.0
        settings = DomeSettings(host=host, port=port, scene=scene, rig_config=str(config) if config else None,
                                link=link, time_scale=time_scale, width=width, height=height, seed=seed,
                                renderer=renderer)
        run_dome(settings, ready_file=ready_file)
