"""Targets and tracks, measured: filter accuracy, ingest throughput, durability.

    python bench/tracking.py [--seeds 5] [--duration 15] [--connections 8]

1. Accuracy: `efiln simulate`'s vehicle flies the paper's spiral at 1.5 m/s,
   read at 10 Hz with 5 % noise, once per seed, into a running service; the
   per-axis MAE of the raw and the filtered fixes it got back.
2. Ingest: wrk posts batches of 100 readings (fresh timestamps each time,
   spread over 4 targets per wrk thread) into the SQLite store for
   --duration seconds; readings/s and latency.
3. Durability: the service is stopped and started again on the same file;
   every acknowledged fix (201 answers x 100) must still be there.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from loadgen import default_model, serve, wrk  # noqa: E402

from efiln import physics  # noqa: E402
from efiln.service.simulator import simulate  # noqa: E402

BATCH = 100

# Each request: the same 100 readings with timestamps no request has used.
INGEST_SCRIPT = """
local fields = {{ {fields} }}
local counter = 0
local tid = 0
local next_tid = 0
function setup(thread)
  next_tid = next_tid + 1
  thread:set("tid", next_tid)
end
function init(args)
  tid = wrk.thread:get("tid")
end
function request()
  counter = counter + 1
  local target = "bench-" .. tid .. "-" .. (counter % 4)
  local t0 = 1765600000 + counter * 10
  local parts = {{}}
  for i, f in ipairs(fields) do
    parts[i] = string.format('{{"t":%.2f,"field":%s}}', t0 + i * 0.1, f)
  end
  local body = '{{"readings":[' .. table.concat(parts, ",") .. '],"noise":0.05}}'
  return wrk.format("POST", "/v1/targets/" .. target .. "/fixes", {{["Content-Type"] = "application/json"}}, body)
end
"""


def stored_raw(url: str) -> int:
    return sum(t["count"] for t in httpx.get(f"{url}/v1/targets").json()["targets"] if t["id"].startswith("bench-"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--duration", type=int, default=15)
    parser.add_argument("--connections", type=int, default=8)
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="efiln-tracking-"))
    env = {"EFILN_MODELS_DIR": str(ROOT / "models"), "EFILN_DATABASE_URL": f"sqlite:///{tmp}/store.sqlite3"}
    with serve(env) as (url, _):
        print("1. spiral, 1.5 m/s, 10 Hz, 5 % noise (per-axis MAE, m)")
        maes = []
        for seed in range(args.seeds):
            r = simulate(
                url, f"spiral-{seed}", "spiral", 1.5, 10.0, 0.05, batch=BATCH, fast=True, seed=seed, log=lambda _: None
            )
            maes.append(r["filtered_mae"])
            print(f"   seed {seed}: raw {r['raw_mae']}  filtered {r['filtered_mae']}")
        print(f"   worst filtered over {args.seeds} seeds: {np.max(maes, axis=0).round(3).tolist()}")

        layout, domain = default_model(url)
        rng = np.random.default_rng(0)
        fields = physics.add_noise(physics.field(layout, domain.sample(BATCH, rng)), 0.05, rng)
        script = tmp / "ingest.lua"
        script.write_text(
            INGEST_SCRIPT.format(fields=", ".join(f"'[{a!r},{b!r},{c!r}]'" for a, b, c in fields.tolist()))
        )
        result = wrk(f"{url}/v1/targets", args.duration, args.connections, script)
        acknowledged = (result["requests"] - result["non_2xx"]) * BATCH
        print(
            f"2. ingest, batches of {BATCH}, SQLite, wrk -t2 -c{args.connections} -d{args.duration}s: "
            f"{result['rps'] * BATCH:,.0f} readings/s ({result['rps']:.1f} batches/s), p50 "
            f"{result['p50'] * 1e3:.1f} ms, "
            f"p99 {result['p99'] * 1e3:.1f} ms, non-2xx {result['non_2xx']} {result['socket_errors']}"
        )
        before = stored_raw(url)
    with serve(env) as (url, _):
        after = stored_raw(url)
    print(
        f"3. restart: {acknowledged:,} readings acknowledged by wrk, {before:,} stored before the restart, "
        f"{after:,} after"
    )
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
