"""The Dockerfile and docker-compose.yml, checked by hand: no Docker engine here.

What a build or `docker compose config` would catch, checked statically: paths
copied exist and are not docker-ignored, the command is a real entry point,
Python and torch match pyproject.toml, every service, volume, variable and
port named exists.
"""

import argparse
import fnmatch
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from efiln import cli
from efiln.service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def dockerfile() -> list[tuple[str, str]]:
    """(instruction, arguments), continuation lines joined."""
    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    lines = [line.strip() for line in text.splitlines() if line.strip() and not line.strip().startswith("#")]
    return [(line.split(None, 1)[0].upper(), line.split(None, 1)[1]) for line in lines]


def instructions(name: str) -> list[str]:
    return [args for inst, args in dockerfile() if inst == name]


def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def env_example() -> dict[str, str]:
    lines = (ROOT / ".env.example").read_text().splitlines()
    return dict(line.split("=", 1) for line in lines if line.strip() and not line.startswith("#"))


def dockerignored(path: str) -> bool:
    patterns = [
        p.strip() for p in (ROOT / ".dockerignore").read_text().splitlines() if p.strip() and not p.startswith("#")
    ]
    return any(fnmatch.fnmatch(path, p.rstrip("/")) or path.startswith(p.rstrip("/") + "/") for p in patterns)


def stage(name: str) -> list[tuple[str, str]]:
    """The instructions of one build stage (FROM ... AS name up to the next FROM)."""
    out: list[tuple[str, str]] = []
    inside = False
    for inst, args in dockerfile():
        if inst == "FROM":
            inside = args.split()[-1] == name
        elif inside:
            out.append((inst, args))
    return out


def test_python_and_torch_match_the_project():
    base = instructions("FROM")[0].split()[0]
    assert base == "python:3.11-slim"
    assert PYPROJECT["project"]["requires-python"] == ">=3.11"
    assert not any(d.startswith("torch") for d in PYPROJECT["project"]["dependencies"])  # the core needs no torch
    torch_pins = [d for d in PYPROJECT["project"]["optional-dependencies"]["train"] if d.startswith("torch")]
    assert torch_pins == ["torch==2.13.0"]
    serve_runs = [args for inst, args in stage("serve") if inst == "RUN"]
    assert not any("torch" in run for run in serve_runs)  # the serving image carries no torch
    assert any(".[serve]" in run for run in serve_runs)
    trainer = stage("trainer")
    torch_install = next(args for inst, args in trainer if inst == "RUN" and "torch" in args)
    assert "torch==2.13.0" in torch_install and "TORCH_INDEX_URL" in torch_install
    assert any(inst == "ARG" and "download.pytorch.org/whl/cpu" in args for inst, args in trainer)  # the CPU wheel
    assert instructions("FROM")[-1] == "serve"  # the default target serves


def test_every_copied_path_exists_and_is_not_ignored():
    copies = instructions("COPY")
    assert copies
    for args in copies:
        *sources, _ = shlex.split(args)
        for source in sources:
            assert (ROOT / source).exists(), source
            assert not dockerignored(source), f"{source} is docker-ignored but copied"
    # what the service needs at run time is in the image
    copied = {s for args in copies for s in shlex.split(args)[:-1]}
    assert {"efiln", "service", "models", "pyproject.toml"} <= copied


def test_command_is_a_real_entry_point_and_runs_as_non_root():
    command = yaml.safe_load([args for inst, args in stage("serve") if inst == "CMD"][-1])
    assert PYPROJECT["project"]["scripts"][command[0]] == "efiln.cli:main"
    assert command[1] in cli.COMMANDS
    parser = argparse.ArgumentParser()
    cli.COMMANDS[command[1]][0](parser.add_subparsers(dest="command"))
    args = parser.parse_args(command[1:])
    assert args.host == "0.0.0.0" and str(args.port) in instructions("EXPOSE")
    user = instructions("USER")[-1]
    assert user not in {"root", "0"}
    assert "/healthz" in instructions("HEALTHCHECK")[0]


def test_compose_services_volumes_and_ports():
    spec = compose()
    services, volumes = spec["services"], set(spec["volumes"])
    assert set(services) == {"api", "postgres", "trainer"}
    used = {v.split(":")[0] for s in services.values() for v in s.get("volumes", [])}
    assert used == volumes  # every named volume is declared, every declared one used
    api = services["api"]
    assert api["deploy"]["replicas"] >= 2
    assert api["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert "healthcheck" in services["postgres"]
    container_ports = {p.split(":")[-1] for p in api["ports"]}
    assert container_ports == set(instructions("EXPOSE"))
    assert services["trainer"]["profiles"] == ["train"]
    trainer = services["trainer"]["command"]
    parser = argparse.ArgumentParser()
    cli.COMMANDS[trainer[1]][0](parser.add_subparsers(dest="command"))
    parser.parse_args(trainer[1:])  # a real subcommand with real options
    assert any(v.startswith("models:") for v in services["trainer"]["volumes"]) and "--out" in trainer


def test_every_variable_is_a_setting_or_comes_from_the_env_file():
    settings = {f"EFILN_{name.upper()}" for name in Settings.model_fields}
    example = env_example()
    text = (ROOT / "docker-compose.yml").read_text()
    for name in re.findall(r"\b(EFILN_[A-Z_]+)", text) + [k for k in example if k.startswith("EFILN_")]:
        assert name in settings, name
    for name in re.findall(r"\$\{([A-Z_]+)", text):
        assert name in example, f"${{{name}}} is not in .env.example"
    for service in compose()["services"].values():
        for name in service.get("environment", {}):
            assert name.startswith(("EFILN_", "POSTGRES_")), name
    for name in re.findall(r"ENV\s+(.*)", (ROOT / "Dockerfile").read_text().replace("\\\n", " ")):
        for var in re.findall(r"(EFILN_[A-Z_]+)=", name):
            assert var in settings, var


def test_no_real_secret_is_committed_and_no_placeholder_works():
    # Empty, so compose's ${VAR:?} refuses a copied example instead of running with known keys.
    for key, value in env_example().items():
        if any(word in key for word in ("PASSWORD", "KEYS")):
            assert value == "", key
    assert ".env" in (ROOT / ".gitignore").read_text().splitlines()


@pytest.mark.parametrize("url_key", ["EFILN_DATABASE_URL"])
def test_compose_points_the_api_at_the_compose_postgres(url_key):
    url = compose()["services"]["api"]["environment"][url_key]
    assert url.startswith("postgresql+psycopg://") and "@postgres:5432/" in url
