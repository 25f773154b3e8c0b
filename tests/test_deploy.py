"""The Dockerfile, docker-compose.yml and the nginx template, checked statically.

What a build or `docker compose config` would catch, without an engine: paths
copied exist and are not docker-ignored, the command is a real entry point,
Python and torch match pyproject.toml, every service, volume, variable and
port named exists, and the one address (nginx on 8000) reaches the replicas.
deploy/smoke.py builds and runs all of it for real (tests/deploy/).
"""

import argparse
import fnmatch
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from efiln import cli, jit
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


def stages() -> list[str]:
    return [args.split()[-1] for inst, args in dockerfile() if inst == "FROM" and " AS " in args.upper()]


def test_python_and_torch_match_the_project():
    base = instructions("FROM")[0].split()[0]
    assert base == "python:3.11-slim"
    # every stage starts from that base or from an earlier stage
    assert all(args.split()[0] in {base, *stages()} for args in instructions("FROM"))
    assert PYPROJECT["project"]["requires-python"] == ">=3.11"
    assert not any(d.startswith("torch") for d in PYPROJECT["project"]["dependencies"])  # the core needs no torch
    torch_pins = [d for d in PYPROJECT["project"]["optional-dependencies"]["train"] if d.startswith("torch")]
    assert torch_pins == ["torch==2.13.0"]
    serve_runs = [args for name in ("build", "serve") for inst, args in stage(name) if inst == "RUN"]
    assert not any("torch" in run or "[train]" in run for run in serve_runs)  # the serving image carries no torch
    assert any(".[serve,grpc]" in run for run in serve_runs)  # the serving image speaks gRPC too
    # multi-stage: the serving stage takes the installed venv, not the build's leftovers
    assert ("COPY", "--from=build /opt/venv /opt/venv") in stage("serve")
    assert not any(inst == "RUN" and "pip install" in args for inst, args in stage("serve"))
    assert instructions("FROM")[stages().index("trainer")].split()[0] == "serve"  # the trainer adds to the service
    trainer = stage("trainer")
    torch_install = next(args for inst, args in trainer if inst == "RUN" and "torch" in args)
    assert "torch==2.13.0" in torch_install and "TORCH_INDEX_URL" in torch_install
    # an extra index, never one that replaces the default (torch's own dependencies live there);
    # an empty TORCH_INDEX_URL means the default index alone
    assert "--index-url" not in torch_install.replace("--extra-index-url", "")
    assert "${TORCH_INDEX_URL:+" in torch_install
    assert "[train]" in torch_install
    assert any(inst == "ARG" and "download.pytorch.org/whl/cpu" in args for inst, args in trainer)  # the CPU wheel
    assert instructions("FROM")[-1] == "serve"  # the default target serves


def test_every_copied_path_exists_and_is_not_ignored():
    copies = instructions("COPY")
    assert copies
    from_context = [args for args in copies if not args.startswith("--from=")]
    for args in from_context:
        *sources, _ = shlex.split(args)
        for source in sources:
            assert (ROOT / source).exists(), source
            assert not dockerignored(source), f"{source} is docker-ignored but copied"
    for args in copies:  # copies between stages name a stage defined above
        if args.startswith("--from="):
            assert args.split()[0].removeprefix("--from=") in stages(), args
    # what the service needs at run time is in the image
    copied = {s for args in from_context for s in shlex.split(args)[:-1]}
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
    assert [args for inst, args in stage("serve") if inst == "USER"][-1] not in {"root", "0"}
    assert "/healthz" in instructions("HEALTHCHECK")[0]


def named_volumes(service: dict) -> set[str]:
    return {v.split(":")[0] for v in service.get("volumes", []) if not v.startswith((".", "/"))}


def test_compose_services_volumes_and_ports():
    spec = compose()
    services, volumes = spec["services"], set(spec["volumes"])
    assert set(services) == {"proxy", "api", "postgres", "trainer"}
    used = set().union(*(named_volumes(s) for s in services.values()))
    assert used == volumes  # every named volume is declared, every declared one used
    for service in services.values():  # bind mounts name files in the repository
        for v in service.get("volumes", []):
            if v.startswith("."):
                assert (ROOT / v.split(":")[0]).exists(), v
    api = services["api"]
    assert api["deploy"] == {"mode": "replicated", "replicas": api["deploy"]["replicas"]}  # mode written out
    assert api["deploy"]["replicas"] >= 2
    # Started beside PostgreSQL: localization is ready without the store, which each replica migrates on first
    # contact (the store away at start and back: tests/service/test_faults.py).
    assert api["depends_on"]["postgres"]["condition"] == "service_started"
    assert "healthcheck" in services["postgres"]
    assert "ports" not in api  # one address: only the proxy publishes
    assert set(api["expose"]) == set(instructions("EXPOSE"))
    assert api["read_only"] is True and {"/tmp", "/data"} <= set(api["tmpfs"])
    assert services["proxy"]["ports"] == ["8000:8000", "8001:8001"]
    assert services["trainer"]["profiles"] == ["train"]
    trainer = services["trainer"]["command"]
    parser = argparse.ArgumentParser()
    cli.COMMANDS[trainer[1]][0](parser.add_subparsers(dest="command"))
    parser.parse_args(trainer[1:])  # a real subcommand with real options
    assert any(v.startswith("models:") for v in services["trainer"]["volumes"]) and "--out" in trainer
    assert "models:/app/models" in api["volumes"] and "/app/models" in instructions("VOLUME")[0]


def nginx_template() -> str:
    mount = next(v for v in compose()["services"]["proxy"]["volumes"] if v.split(":")[1] == "/etc/nginx/templates")
    templates = list((ROOT / mount.split(":")[0]).glob("*.template"))
    assert len(templates) == 1
    return templates[0].read_text()


def test_the_proxy_reaches_every_replica_and_re_resolves_them():
    conf = "\n".join(line.split("#")[0] for line in nginx_template().splitlines())
    published = compose()["services"]["proxy"]["ports"][0].split(":")[-1]
    assert re.search(rf"\blisten\s+{published}\s*;", conf)
    # the replicas by their service name and the port the image exposes, through a variable:
    # re-resolved while running (resolver from the image's entrypoint), not once at start
    (target,) = re.findall(r"set\s+\$(\w+)\s+http://([\w.-]+):(\d+)\s*;", conf)
    assert target[1] == "api" and target[1] in compose()["services"] and target[2] in instructions("EXPOSE")
    assert re.search(r"resolver\s+\$\{NGINX_LOCAL_RESOLVERS\}", conf)
    assert set(re.findall(r"proxy_pass\s+([^;]+);", conf)) == {f"${target[0]}"}
    next_upstream = re.search(r"proxy_next_upstream\s+([^;]+);", conf).group(1).split()
    assert {"error", "timeout", "http_502"} <= set(next_upstream)
    assert "non_idempotent" not in conf  # a POST that reached a replica is never resent (ingest stores it)
    # the body limit is the service's to enforce
    limit = re.search(r"client_max_body_size\s+(\d+)m", conf)
    assert limit and int(limit.group(1)) * 2**20 >= Settings.model_fields["max_body_bytes"].default


def test_the_grpc_port_reaches_the_replicas_grpc_port():
    """:8001 on the proxy is HTTP/2 to the replicas' gRPC port: the image's EFILN_GRPC_PORT, exposed, and
    a real setting; re-resolved as the HTTP replicas are."""
    env = dict(re.findall(r"(EFILN_[A-Z_]+)=(\S+)", " ".join(args for inst, args in stage("serve") if inst == "ENV")))
    port = env["EFILN_GRPC_PORT"]
    assert Settings(grpc_port=int(port)).grpc_port == int(port)
    assert port in instructions("EXPOSE") and port in compose()["services"]["api"]["expose"]
    assert f"{port}:{port}" in compose()["services"]["proxy"]["ports"]
    assert "grpc" in PYPROJECT["project"]["optional-dependencies"]
    conf = "\n".join(line.split("#")[0] for line in nginx_template().splitlines())
    servers = re.findall(r"server\s*\{(.*?)\n\}", conf, flags=re.S)
    (grpc,) = [s for s in servers if "grpc_pass" in s]
    assert re.search(rf"\blisten\s+{port}\s+http2\s*;", grpc)  # HTTP/2 in cleartext, as gRPC clients speak it
    (target,) = re.findall(r"set\s+\$(\w+)\s+grpc://([\w.-]+):(\d+)\s*;", grpc)
    assert target[1] == "api" and target[2] == port
    assert set(re.findall(r"grpc_pass\s+([^;]+);", grpc)) == {f"${target[0]}"}  # through the resolver
    limit = re.search(r"client_max_body_size\s+(\d+)m", grpc)
    assert limit and int(limit.group(1)) * 2**20 >= Settings.model_fields["max_body_bytes"].default


def test_the_proxy_streams_events_unbuffered():
    """The stream paths have a location of their own: nothing buffered, an idle stream kept for an hour."""
    conf = "\n".join(line.split("#")[0] for line in nginx_template().splitlines())
    locations = dict(re.findall(r"location\s+~\s+(\S+)\s*\{([^}]*)\}", conf))
    streams = [body for pattern, body in locations.items() if re.search(pattern, "/v1/targets/auv-1/stream")]
    assert len(streams) == 1, "one location for the stream paths"
    (body,) = streams
    assert re.search(pattern := next(p for p, b in locations.items() if b == body), "/v1/targets/stream")
    assert not re.search(pattern, "/v1/targets/auv-1/track") and not re.search(pattern, "/v1/targets/auv-1/fixes")
    directives = dict(re.findall(r"^\s*(\w+)\s+([^;]+);", body, flags=re.M))
    assert directives["proxy_buffering"] == "off" and directives["proxy_http_version"] == "1.1"
    assert directives["proxy_read_timeout"] in {"1h", "3600s", "3600"}
    assert directives["proxy_pass"].startswith("$")  # the same re-resolved replicas


def test_the_stand_ins_are_named_as_the_product_names_them():
    """deploy/standins/ builds the images compose and the Dockerfile pull, under their names."""
    build = (ROOT / "deploy/standins/build.sh").read_text()
    defaults = dict(re.findall(r'(\w+_IMAGE)="\$\{\w+:-([^}]+)\}"', build))
    pulled = {instructions("FROM")[0].split()[0]} | {
        s["image"] for s in compose()["services"].values() if "build" not in s
    }
    assert set(defaults.values()) == pulled
    for name in ("postgres", "nginx"):
        assert (ROOT / "deploy/standins" / name / "Containerfile").exists()


def test_every_variable_is_a_setting_or_comes_from_the_env_file():
    settings = {f"EFILN_{name.upper()}" for name in Settings.model_fields} | set(jit.VARIABLES)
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


def k8s() -> dict[tuple[str, str], dict]:
    docs = [d for f in sorted((ROOT / "deploy/k8s").glob("*.yaml")) for d in yaml.safe_load_all(f.read_text()) if d]
    return {(d["kind"], d["metadata"].get("name") or d["metadata"]["generateName"]): d for d in docs}


def test_the_kubernetes_manifests_match_the_images_ports_and_settings():
    from efiln.service.main import create_app

    objects, services = k8s(), compose()["services"]
    deployment = objects[("Deployment", "efiln-api")]
    pod = deployment["spec"]["template"]
    (api,) = pod["spec"]["containers"]
    assert api["image"] == services["api"]["image"]
    assert api["args"] == yaml.safe_load([args for inst, args in stage("serve") if inst == "CMD"][-1])
    (port,) = api["ports"]
    assert str(port["containerPort"]) in instructions("EXPOSE")
    # probes on real routes, readiness on /readyz
    routes = set(create_app(Settings()).openapi()["paths"])
    assert api["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert api["livenessProbe"]["httpGet"]["path"] in instructions("HEALTHCHECK")[0]
    for probe in ("readinessProbe", "livenessProbe"):
        assert api[probe]["httpGet"]["path"] in routes and api[probe]["httpGet"]["port"] == port["name"]
    # settings: every variable is a setting; the secret carries what compose takes from .env
    settings = {f"EFILN_{name.upper()}" for name in Settings.model_fields}
    assert {e["name"] for e in api["env"]} <= settings
    assert any(e.get("secretRef", {}).get("name") == "efiln" for e in api["envFrom"])
    assert "EFILN_DATABASE_URL" not in {e["name"] for e in api["env"]}  # a secret: it carries the password
    # as the image: non-root (its uid), read-only root, writable /tmp and /data, bundles under EFILN_MODELS_DIR
    uid = re.search(r"useradd .*--uid (\d+)", " ".join(instructions("RUN"))).group(1)
    assert pod["spec"]["securityContext"]["runAsUser"] == int(uid) and pod["spec"]["securityContext"]["runAsNonRoot"]
    assert api["securityContext"]["readOnlyRootFilesystem"] is True
    mounts = {m["mountPath"]: m["name"] for m in api["volumeMounts"]}
    models_dir = next(e["value"] for e in api["env"] if e["name"] == "EFILN_MODELS_DIR")
    assert {"/tmp", "/data", models_dir} <= set(mounts) and models_dir in instructions("VOLUME")[0]
    assert pod["spec"]["terminationGracePeriodSeconds"] > Settings.model_fields["shutdown_timeout_s"].default
    assert deployment["spec"]["replicas"] >= 2
    # the Service selects these pods and targets the port by name; the autoscaler scales this Deployment
    service = objects[("Service", "efiln")]
    labels = pod["metadata"]["labels"]
    assert service["spec"]["selector"].items() <= labels.items()
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert service["spec"]["ports"][0]["targetPort"] == port["name"]
    hpa = objects[("HorizontalPodAutoscaler", "efiln-api")]
    assert hpa["spec"]["scaleTargetRef"]["name"] == "efiln-api" and hpa["spec"]["minReplicas"] >= 2
    # the trainer Job: the trainer image, a real command, writing into the claim the API pods read
    job = objects[("Job", "efiln-train-")]["spec"]["template"]["spec"]
    (trainer,) = job["containers"]
    assert trainer["image"] == services["trainer"]["image"]
    parser = argparse.ArgumentParser()
    cli.COMMANDS[trainer["args"][1]][0](parser.add_subparsers(dest="command"))
    out = parser.parse_args(trainer["args"][1:]).out
    claims = {v["name"]: v["persistentVolumeClaim"]["claimName"] for v in job["volumes"] + pod["spec"]["volumes"]
              if "persistentVolumeClaim" in v}  # fmt: skip
    trainer_mounts = {m["mountPath"]: m["name"] for m in trainer["volumeMounts"]}
    assert claims[trainer_mounts[out]] == claims[mounts[models_dir]] == "efiln-models"
    assert ("PersistentVolumeClaim", "efiln-models") in objects
    # migrations as a Job of the serving image, and the API pods leave the schema to it
    (migrate,) = objects[("Job", "efiln-migrate-")]["spec"]["template"]["spec"]["containers"]
    assert migrate["image"] == api["image"] and migrate["args"] == ["efiln", "db", "upgrade"]
    assert any(e.get("secretRef", {}).get("name") == "efiln" for e in migrate["envFrom"])
    assert {"name": "EFILN_MIGRATE_ON_START", "value": "false"} in api["env"]
