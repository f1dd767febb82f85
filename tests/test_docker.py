"""The container files agree with the CLI (CI has no Docker engine: check them statically)."""

import json
import re
import tomllib
from pathlib import Path

import pytest
import yaml
from parscale.server.case import example_path
from parscale.server.cli import _build_parser

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = (ROOT / "docker" / "Dockerfile").read_text()
COMPOSE = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())


def instruction(name: str) -> list[str]:
    """The exec-form JSON array of a Dockerfile instruction (line continuations joined)."""
    text = DOCKERFILE.replace("\\\n", " ")
    match = re.search(rf"^{name}\s+(.*)$", text, re.MULTILINE)
    assert match, f"no {name} in the Dockerfile"
    body = match.group(1)
    if name == "HEALTHCHECK":
        body = body[body.index("CMD") + 3 :]
    value = json.loads(body.strip())
    assert isinstance(value, list), f"{name} must use the exec form"
    return value


def parses(argv: list[str]):
    try:
        return _build_parser().parse_args(argv)
    except SystemExit:
        pytest.fail(f"the CLI refuses {argv}")


def test_entrypoint_is_the_console_script_and_its_command_parses():
    entry, cmd = instruction("ENTRYPOINT"), instruction("CMD")
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert entry[0] in scripts
    args = parses(entry[1:] + cmd)
    assert args.command == "serve"
    example_path(args.example)
    port = args.bind.rsplit(":", 1)[1]
    assert f"EXPOSE {port}" in DOCKERFILE


def test_healthcheck_pings_the_served_port():
    health = instruction("HEALTHCHECK")
    args = parses(health[1:])
    assert args.command == "ping"
    served = parses(instruction("ENTRYPOINT")[1:] + instruction("CMD")).bind.rsplit(":", 1)[1]
    assert args.server == f"tcp://127.0.0.1:{served}"


def test_copied_sources_exist():
    for src in re.findall(r"^COPY\s+(.+?)\s+\S+$", DOCKERFILE, re.MULTILINE):
        for part in src.split():
            assert (ROOT / part).exists(), part


def test_compose_services_parse_and_point_at_each_other():
    services = COMPOSE["services"]
    server, dem = services["server"], services["mock-dem"]
    entry = instruction("ENTRYPOINT")
    served = parses(entry[1:] + server["command"])
    assert served.command == "serve"
    port = served.bind.rsplit(":", 1)[1]
    assert any(p.endswith(f":{port}") for p in server["ports"])
    client = parses(dem["entrypoint"][1:] + dem["command"])
    assert client.command == "mock-dem"
    assert client.server == f"tcp://server:{port}"
    assert dem["depends_on"]["server"]["condition"] == "service_healthy"


@pytest.mark.parametrize("name", ["Dockerfile", "Dockerfile.liggghts"])
def test_the_images_compile_the_kernels_at_build_time_into_a_cache_the_user_owns(name):
    """``parscale compile`` runs at build time as the image's user, with NUMBA_CACHE_DIR in
    that user's home: a container's first step compiles nothing and can read the cache."""
    text = (ROOT / "docker" / name).read_text()
    lines = [line.strip() for line in text.splitlines()]
    user = lines.index("USER parscale")
    cache = next(i for i, line in enumerate(lines) if line.startswith("ENV NUMBA_CACHE_DIR="))
    compiled = lines.index("RUN parscale compile")
    assert user < cache < compiled
    assert lines[cache].split("=", 1)[1].startswith("/home/parscale/")
