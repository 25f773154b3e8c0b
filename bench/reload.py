"""Reloads under load: wrk drives /v1/localize while models change underneath.

    python -m bench reload [--duration 10] [--connections 8]

Serves a copy of models/ with an admin key; while wrk posts batch-1 (and
batch-100) localize requests for --duration seconds, a new version is added
and POST /v1/models/reload called every half second, with a tampered bundle
among them. Prints wrk's error counts (they must be zero), the reloads done
and what the last one refused.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import threading
from pathlib import Path

import httpx
import numpy as np

from bench.loadgen import default_model, post_script, serve, wrk
from efiln import physics

ROOT = Path(__file__).resolve().parents[1]


def add_version(root: Path, source: Path, version: int, tamper: bool = False) -> Path:
    target = root / "efiln" / str(version)
    shutil.copytree(source, target)
    manifest = target / "manifest.json"
    text = manifest.read_text()
    manifest.write_text(text.replace(f'"version": {int(source.name)}', f'"version": {version}'))
    if tamper:
        weights = target / "weights.safetensors"
        data = bytearray(weights.read_bytes())
        data[-1] ^= 0xFF
        weights.write_bytes(bytes(data))
    return target


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=int, default=10)
    parser.add_argument("--connections", type=int, default=8)
    args = parser.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="efiln-reload-"))
    models = tmp / "models"
    shutil.copytree(ROOT / "models", models)
    newest = max((p for p in (models / "efiln").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    env = {
        "EFILN_MODELS_DIR": str(models),
        "EFILN_ADMIN_KEYS": "bench-admin",
        "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store.sqlite3",
    }
    with serve(env) as server:
        url = server.url
        layout, domain = default_model(url)
        script = post_script(tmp, "one", {"fields": physics.field(layout, domain.sample(1, np.random.default_rng(0)))})

        reloads, reports, stop = [], [], threading.Event()

        def reloader():
            version = int(newest.name)
            while not stop.wait(0.5):
                version += 1
                add_version(models, newest, version, tamper=(version % 4 == 0))
                r = httpx.post(f"{url}/v1/models/reload", headers={"X-API-Key": "bench-admin"}, timeout=30)
                reloads.append(r.status_code)
                reports.append(r.json())

        thread = threading.Thread(target=reloader)
        thread.start()
        result = wrk(f"{url}/v1/localize", args.duration, args.connections, script)
        stop.set()
        thread.join()
        final = httpx.get(f"{url}/v1/models/efiln").json()
    refused = sorted(Path(p).name for r in reports for p in r["refused"])
    print(f"wrk -t2 -c{args.connections} -d{args.duration}s on /v1/localize (batch 1) while reloading every 0.5 s:")
    print(
        f"  {result['requests']:,} requests, {result['rps']:,.0f} req/s, non-2xx {result['non_2xx']}, socket "
        f"errors: {result['socket_errors'] or 'none'}"
    )
    print(
        f"  {len(reloads)} reloads, statuses {sorted(set(reloads))}; tampered versions refused: {sorted(set(refused))}"
    )
    print(f"  default after: {final['default']} (versions served: {[v['version'] for v in final['versions']]})")
    shutil.rmtree(tmp, ignore_errors=True)
