"""The lab install without a Docker engine: docker-compose.yml against the Compose Specification's JSON
Schema (vendored in deploy/), its structure, and that the image runs the same commands as the tests:
each compose command is the one the command-line table (lightdome.stack.commands) builds for the
compose settings, so the file cannot drift from ``lightdome up`` (which tests/system/test_up.py runs)."""

from __future__ import annotations

import copy
import json
import re
import shlex
from pathlib import Path

import jsonschema
import pytest
import typer
import yaml

from lightdome.cli import app
from lightdome.models.rig_config import RigConfig
from lightdome.stack import commands
from lightdome.stack.commands import StackOptions, build_stack
from tests.conftest import REPO

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SCHEMA = json.loads((REPO / "deploy" / "compose-spec.schema.json").read_text())
# The file names its draft by an http:// URI that jsonschema does not map; name the draft explicitly.
VALIDATOR = jsonschema.Draft201909Validator(SCHEMA)
LIGHTDOME_SERVICES = ("rig", "rig-hardware", "jobs", "worker", "render", "web")


def _expand(arg: str) -> str:
    """Compose's ${VAR:-default} with the default, as compose does when VAR is unset."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", arg)


def parse_cli(args: list[str]):
    """Parse ``lightdome ARGS`` with the real command line (nothing runs): the command path and context."""
    cmd = typer.main.get_command(app)
    path, rest = [], list(args)
    while hasattr(cmd, "commands"):  # a command group (typer vendors click, so no isinstance here)
        name = rest.pop(0)
        sub = cmd.commands.get(name)
        assert sub is not None, f"`lightdome {' '.join(path + [name])}` is not a command"
        cmd, path = sub, path + [name]
    ctx = cmd.make_context(" ".join(["lightdome", *path]), rest)
    return " ".join(path), ctx


def test_compose_file_is_valid_against_the_compose_spec():
    VALIDATOR.validate(COMPOSE)
    broken = copy.deepcopy(COMPOSE)
    broken["services"]["web"]["comand"] = ["web"]  # a typo must be caught, so the check can fail
    with pytest.raises(jsonschema.ValidationError):
        VALIDATOR.validate(broken)


def test_compose_services_profiles_volumes_and_health():
    services = COMPOSE["services"]
    assert {"redis", "rig", "worker", "render", "web", "jobs"} <= set(services)
    assert services["rig"]["profiles"] == ["sim"]
    hw = services["rig-hardware"]
    assert hw["profiles"] == ["hardware"]
    assert "/dev/ttyDXL:/dev/ttyDXL" in hw["devices"]
    assert "rig" in hw["networks"]["default"]["aliases"]  # the gateway reaches either rig as http://rig
    for name in LIGHTDOME_SERVICES:
        s = services[name]
        assert s["image"] == "lightdome:latest" and s["build"]["dockerfile"] == "deploy/Dockerfile", name
        assert s["env_file"] == "deploy/lightdome.env", name  # the token comes from the env file
        assert "healthcheck" in s, f"{name} has no health check"
        assert "LIGHTDOME_TOKEN" not in json.dumps(s.get("environment", {})), f"{name}: token in the file"
    assert "healthcheck" in services["redis"]
    # scalable: no fixed container name or published port on the worker
    assert "container_name" not in services["worker"] and "ports" not in services["worker"]
    # stores in named volumes, shared where they must be
    assert set(COMPOSE["volumes"]) >= {"captures", "objects", "redis-data"}
    assert any(v.startswith("objects:/data/objects") for v in services["worker"]["volumes"])
    assert any(v.startswith("objects:/data/objects") for v in services["render"]["volumes"])
    assert any(v.startswith("captures:/data/captures") for v in services["rig"]["volumes"])
    # only the dashboard is published, and only on this machine
    published = {n: s["ports"] for n, s in services.items() if "ports" in s}
    assert published == {"web": ["127.0.0.1:8080:8080"]}
    env_example = (REPO / "deploy" / "lightdome.env.example").read_text()
    assert re.search(r"^LIGHTDOME_TOKEN=", env_example, re.M)


def test_image_entry_point_is_the_console_script():
    dockerfile = (REPO / "deploy" / "Dockerfile").read_text()
    m = re.search(r"^ENTRYPOINT\s+(\[.*\])\s*$", dockerfile, re.M)
    assert m and json.loads(m.group(1)) == ["lightdome"]
    pyproject = (REPO / "pyproject.toml").read_text()
    assert re.search(r'^lightdome\s*=\s*"lightdome\.cli:main"', pyproject, re.M)
    for path in re.findall(r"^COPY\s+(\S+)", dockerfile, re.M):  # every file the image needs exists
        for p in path.split():
            assert (REPO / p).exists(), f"Dockerfile copies {p}, which is missing"


def test_compose_commands_are_the_commands_the_tests_run(tmp_path):
    """Each compose command parses with the real CLI, and is one `lightdome up` (the system test) runs."""
    opts = StackOptions(data_dir=tmp_path)
    specs = build_stack(opts)
    up_commands = {parse_cli(s.argv[3:])[0] for s in specs}  # argv = python -m lightdome ...
    assert up_commands == {"sim dome", "rig", "jobs-api", "worker", "render", "web"}
    for name in LIGHTDOME_SERVICES:
        args = [_expand(a) for a in COMPOSE["services"][name]["command"]]
        command, ctx = parse_cli(args)
        if command == "up":  # the sim rig container: a subset of `lightdome up`
            only = set(ctx.params["only"].split(","))
            assert only == {"dome", "rig"}
            continue
        assert command in up_commands, f"compose runs `lightdome {command}`, which the tests never run"
    # the same options in both where it matters: the render service serves, the web gateway fronts all
    render = next(s for s in specs if s.name == "render").argv
    assert "--serve" in render and "--serve" in COMPOSE["services"]["render"]["command"]
    # the job API knows the folders (issue 16): outs only in objects/, never in captures/
    jobs = parse_cli(next(s for s in specs if s.name == "jobs").argv[3:])[1].params
    assert jobs["objects_dir"] == str(opts.objects_dir.resolve())
    assert jobs["captures_dir"] == str(opts.captures_dir.resolve())
    assert jobs["data_root"] == str(opts.data_dir.resolve())
    compose_jobs = parse_cli([_expand(a) for a in COMPOSE["services"]["jobs"]["command"]])[1].params
    assert compose_jobs["objects_dir"] == "/data/objects" and compose_jobs["captures_dir"] == "/data/captures"
    web = parse_cli([_expand(a) for a in COMPOSE["services"]["web"]["command"]])[1].params
    assert web["rig_url"] == "http://rig:8001" and web["objects_dir"] == Path("/data/objects")


def _port(argv: list[str]) -> int:
    return int(argv[argv.index("--port") + 1])


def _health_port(service: dict) -> int:
    m = re.search(r"http://127\.0\.0\.1:(\d+)/healthz", " ".join(service["healthcheck"]["test"]))
    assert m, service["healthcheck"]
    return int(m.group(1))


def test_each_compose_command_is_the_one_the_table_builds(tmp_path):
    """Rebuild every compose command from the table with the compose settings (paths in the container,
    the services' names on the compose network, their ports): a renamed option, a dropped argument or a
    port that one service changes and another still uses makes this fail."""
    services = COMPOSE["services"]
    scene = "${LIGHTDOME_SCENE:-can}"  # compose substitutes it; the table passes it through
    up_port = _port(services["rig"]["command"])
    sim = StackOptions.ports(up_port)  # `lightdome up --port P` in the sim rig container: rig P+1, dome P+4
    port = {"rig": sim["rig"], "jobs": _port(services["jobs"]["command"]),
            "render": _port(services["render"]["command"]), "web": _port(services["web"]["command"])}
    expected = {
        "rig": commands.up(only="dome,rig", data_dir="/data", host="0.0.0.0", port=up_port, scene=scene,
                           time_scale=1),
        "rig-hardware": commands.rig(config="/etc/lightdome/rig.yaml", data_dir="/data/captures",
                                     host="0.0.0.0", port=port["rig"]),
        "jobs": commands.jobs_api(host="0.0.0.0", port=port["jobs"], data_root="/data",
                                  objects_dir="/data/objects", captures_dir="/data/captures"),
        "worker": commands.worker(concurrency=1),
        "render": commands.render(stores="/data/objects", host="0.0.0.0", port=port["render"]),
        "web": commands.web(host="0.0.0.0", port=port["web"], rig_url=f"http://rig:{port['rig']}",
                            jobs_url=f"http://jobs:{port['jobs']}", render_url=f"http://render:{port['render']}",
                            captures_dir="/data/captures", objects_dir="/data/objects", scene=scene,
                            dome_url=f"http://rig:{sim['dome']}"),
    }
    assert set(expected) == set(LIGHTDOME_SERVICES)
    for name, argv in expected.items():
        assert services[name]["command"] == argv, f"compose's {name} command is not the table's"
    # every health check asks the port its service listens on (both rigs answer as `rig`)
    for name in ("rig", "rig-hardware"):
        assert _health_port(services[name]) == port["rig"], name
    for name in ("jobs", "render", "web"):
        assert _health_port(services[name]) == port[name], name
    assert services["web"]["ports"] == [f"127.0.0.1:{port['web']}:{port['web']}"]
    # the sim rig container runs processes of the table that `lightdome up` knows
    only = set(services["rig"]["command"][services["rig"]["command"].index("--only") + 1].split(","))
    assert only == {"dome", "rig"} and only <= {s.name for s in build_stack(StackOptions(data_dir=tmp_path))}


def test_stack_uses_the_embedded_broker_without_redis_and_redis_with_it(tmp_path):
    embedded = build_stack(StackOptions(data_dir=tmp_path / "a"))
    assert all(s.env["LIGHTDOME_REDIS_URL"] == "" for s in embedded)
    assert {s.env["LIGHTDOME_DATA_DIR"] for s in embedded} == {str((tmp_path / "a/run/broker").resolve())}
    with_redis = build_stack(StackOptions(data_dir=tmp_path / "b", redis_url="redis://127.0.0.1:1/0"))
    assert {s.env["LIGHTDOME_REDIS_URL"] for s in with_redis} == {"redis://127.0.0.1:1/0"}
    tokens = {s.env["LIGHTDOME_TOKEN"] for s in with_redis}
    assert len(tokens) == 1 and len(tokens.pop()) >= 20  # one fresh random token shared by all
    # the simulated rig's configuration points at the dome that the stack starts
    cfg = RigConfig.load(tmp_path / "b" / "run" / "rig.yaml")
    assert cfg.mode == "sim" and cfg.camera.url.endswith(":8765")
    assert cfg.serial.port == str((tmp_path / "b/run/servos").resolve())


def test_hardware_config_means_no_simulated_dome(tmp_path):
    cfg = REPO / "deploy" / "rig-hardware.yaml"
    specs = build_stack(StackOptions(data_dir=tmp_path, rig_config=cfg))
    assert [s.name for s in specs] == ["rig", "jobs", "worker-1", "render", "web"]
    rig = next(s for s in specs if s.name == "rig")
    assert rig.argv[rig.argv.index("--config") + 1] == str(cfg)
    web = next(s for s in specs if s.name == "web")
    assert web.env["LIGHTDOME_MODE"] == "hardware" and "--mode" in web.argv


def test_sample_hardware_config_and_udev_rule_agree():
    cfg = RigConfig.load(REPO / "deploy" / "rig-hardware.yaml")
    assert cfg.mode == "hardware" and cfg.serial.port == "/dev/ttyDXL" and cfg.serial.baud == 1_000_000
    assert sorted(a.id for a in cfg.axes.values()) == [1, 2, 3, 4]
    rule = (REPO / "deploy" / "99-lightdome-dynamixel.rules").read_text()
    line = " ".join(x.strip().rstrip("\\") for x in rule.splitlines() if x.strip() and not x.startswith("#"))
    assert 'ATTRS{idVendor}=="0403"' in line and 'ATTRS{idProduct}=="6014"' in line
    assert 'SYMLINK+="ttyDXL"' in line
    run = re.search(r"RUN\+=\"(.*)\"", line).group(1)
    assert shlex.split(run)[:2] == ["/bin/sh", "-c"] and "echo 1 > " in run and "latency_timer" in run


def _commands(text: str) -> list[str]:
    """The command lines of a text's ```bash blocks, comments stripped, spaces normalised."""
    lines = [ln for block in re.findall(r"```bash\n(.*?)```", text, re.S) for ln in block.splitlines()]
    return [" ".join(ln.split("#")[0].split()) for ln in lines if ln.split("#")[0].strip()]


def test_readme_deploy_commands_are_what_compose_and_the_worker_cli_support():
    """The README's deploy section: its `--scale worker=N` line is one of the compose file's own (and the
    worker service stays scalable), and its worker-machine command parses with the real `lightdome worker`,
    Redis URL and S3 endpoint included (credentials in the environment, never on the command line)."""
    readme = (REPO / "README.md").read_text()
    section = readme.split("\n## Deploy", 1)[1].split("\n## ", 1)[0]
    cmds = _commands(section)
    header = [" ".join(ln.lstrip("# ").split("#")[0].split())
              for ln in (REPO / "docker-compose.yml").read_text().splitlines() if ln.startswith("#")]
    scale = [c for c in cmds if "--scale worker=" in c]
    assert scale and set(scale) <= set(header), (scale, header)
    worker = COMPOSE["services"]["worker"]
    assert "container_name" not in worker and "ports" not in worker
    assert parse_cli(worker["command"])[0] == "worker"
    (machine,) = [c for c in cmds if " worker " in f"{c} " and "lightdome" in c]
    argv = shlex.split(machine)
    i = next(k for k, a in enumerate(argv) if a.endswith("lightdome"))
    assert {e.partition("=")[0] for e in argv[:i]} == {"AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"}
    command, ctx = parse_cli(argv[i + 1:])
    assert command == "worker"
    assert ctx.params["redis"].startswith("redis://") and ctx.params["s3_endpoint"].startswith("http://")


def _merge(base: dict, over: dict) -> dict:
    """Compose's merge of an override file: mappings merge key by key, sequences and scalars are replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def test_the_lab_network_override_opens_redis_with_a_password_to_every_service():
    """deploy/compose.lab-network.yml (the README's way to let worker machines in): Redis published with
    requirepass, and every lightdome service's LIGHTDOME_REDIS_URL carrying the same password."""
    text = (REPO / "deploy" / "compose.lab-network.yml").read_text()
    merged = _merge(COMPOSE, yaml.safe_load(text))
    VALIDATOR.validate(merged)
    redis = merged["services"]["redis"]
    assert "--requirepass" in redis["command"] and "--appendonly" in redis["command"]
    assert redis["ports"] == ["${LIGHTDOME_REDIS_BIND:-0.0.0.0}:6379:6379"]
    assert redis["healthcheck"]["test"] == COMPOSE["services"]["redis"]["healthcheck"]["test"]  # redis-cli ping
    assert "LIGHTDOME_REDIS_PASSWORD" in redis["environment"]["REDISCLI_AUTH"]  # which redis-cli reads
    for name in LIGHTDOME_SERVICES:
        env = merged["services"][name]["environment"]
        assert env["LIGHTDOME_REDIS_URL"].startswith("redis://:${LIGHTDOME_REDIS_PASSWORD"), name
        assert env["LIGHTDOME_REDIS_URL"].endswith("@redis:6379/0"), name
        assert env["LIGHTDOME_ALLOWED_HOSTS"] == COMPOSE["services"][name]["environment"]["LIGHTDOME_ALLOWED_HOSTS"]
    readme = (REPO / "README.md").read_text()
    assert "deploy/compose.lab-network.yml" in readme
