"""Make store_0004.json: a store as the code of commit 5df546b writes it (schema revision 0004), every row
of it, and what that code's service answers for it; tests/service/test_migrations.py upgrades it to the
newest revision and checks that nothing is lost and the tracks answer the same.

It must run with that commit's code, not this checkout's: a checkout of 5df546b, its package put together
under one name, then this script with that on the path:

    git worktree add /tmp/efiln-5df546b 5df546b
    mkdir -p /tmp/basepkg && cp -r /tmp/efiln-5df546b/efiln /tmp/basepkg/
    ln -sfn /tmp/efiln-5df546b/service /tmp/basepkg/efiln/service
    ln -sfn /tmp/efiln-5df546b/training /tmp/basepkg/efiln/training
    PYTHONPATH=/tmp/basepkg python tests/service/data/make_store_fixture.py

What the store holds, one target per shape a store of that code can hold:
- auv-packed: rows as 0004 writes them (packed states), from batches of two bundles, in order, out of
  order within the reorder window (a rerun), late, resent (duplicates), an outlier (the newest state has
  an outlier in a row and is flagged gated), with depths and a noise floor;
- auv-json: the same batches, its filtered fixes' states as JSON (format 2), in revision 0003's shape;
- auv-unstated: raw fixes with a reading but no stated noise, states as JSON, in revision 0002's shape;
- auv-bare: rows with no covariance, state, reading nor stated noise, a filtered fix with no velocity,
  and the target's state in the per-axis JSON format, in revision 0001's shape.
The answers: /latest (raw, filtered) and /track (raw, filtered, smoothed) of each target; then a batch
posted to each ("after"): new readings and, but on auv-bare, one within the reorder window, which reruns
from a stored state. Its answer and the tracks after it are those of the store as written (packed states,
stated noise), which the upgraded store is held to; auv-bare's is the bare store's own, whose rerun the
upgrade changes (its fixes gain states), so it gets new readings only.
"""

from __future__ import annotations

import argparse
import base64
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, select, update

from efiln import physics
from efiln.service import migrate
from efiln.service.main import create_app
from efiln.service.settings import Settings
from efiln.service.store import fixes, schema_info, targets
from efiln.tracking import TrackState

HERE = Path(__file__).resolve().parent
TABLES = {"efiln_targets": targets, "efiln_fixes": fixes, "efiln_schema": schema_info}
BINARY = {"packed_state"}
KINDS = [("latest", "raw"), ("latest", "filtered"), ("track", "raw"), ("track", "filtered"), ("track", "smoothed")]


def readings(rng, times, offset, z=False, outlier=None):
    """Readings of a vehicle at 1 m/s in x, 0.5 m/s in z, fields with 1 % noise; `z`: each with its depth;
    the reading at t = `outlier` 20 m off the track (the filter gates it)."""
    points = np.array([[20.0 + offset + (t - 100.0), 40.0 + offset, 55.0 + 0.5 * (t - 100.0)] for t in times])
    points[:, 1] += [20.0 if t == outlier else 0.0 for t in times]
    fields = physics.field(physics.paper_layout(), points) * (1.0 + 0.01 * rng.standard_normal((len(times), 3)))
    out = [{"t": float(t), "field": f} for t, f in zip(times, fields.tolist(), strict=True)]
    if z:
        for item, p in zip(out, points.tolist(), strict=True):
            item |= {"z": p[2] + 0.1, "z_std": 0.5}
    return out


def batches(offset: float, stated: bool) -> list[dict]:
    """The batches each target is written with (stated: noises of its own; else the ingest's default)."""
    rng = np.random.default_rng(int(offset) + 29)
    noise = {"noise": 0.02, "noise_floor": 1e-6} if stated else {}
    depth = stated
    return [
        {"model": "efiln@2", "readings": readings(rng, [100.0, 101.0, 102.0, 103.0, 104.0], offset), **noise},
        {"model": "efiln@3", "readings": readings(rng, [107.0, 105.0, 106.0], offset, z=depth), **noise},
        {"model": "efiln@2", "readings": readings(rng, [103.5, 108.0], offset)},  # 103.5: a rerun from 103
        {"model": "efiln@3", "readings": readings(rng, [105.0, 109.0, 109.0], offset), **noise},  # duplicates
        {"model": "efiln@2", "readings": readings(rng, [60.0, 110.0, 110.5], offset, outlier=110.5)},  # 60: late
    ]


def after(offset: float, rerun: bool) -> dict:
    rng = np.random.default_rng(int(offset) + 92)
    times = [111.0, 106.5, 112.0] if rerun else [111.0, 112.0]
    return {"model": "efiln@3", "readings": readings(rng, times, offset)}


TARGETS = {  # id: (offset of its trajectory, noises stated, gets a rerun after)
    "auv-packed": (0.0, True, True),
    "auv-json": (10.0, True, True),
    "auv-unstated": (20.0, False, True),
    "auv-bare": (30.0, False, False),
}


def client(models: Path, url: str) -> TestClient:
    return TestClient(create_app(Settings(models_dir=models, database_url=url)))


def answers(http: TestClient, target: str) -> dict:
    out = {}
    for route, kind in KINDS:
        r = http.get(f"/v1/targets/{target}/{route}", params={"kind": kind})
        assert r.status_code == 200, r.text
        out[f"{route}/{kind}"] = r.json()
    return out


def post(http: TestClient, target: str, batch: dict) -> dict:
    r = http.post(f"/v1/targets/{target}/fixes", json=batch)
    assert r.status_code == 201, r.text
    return r.json()


def as_json_states(engine, target: str) -> None:
    """The target's filtered fixes' states as JSON (TrackState.to_dict, as the store wrote it), none packed."""
    with engine.begin() as conn:
        rows = conn.execute(select(fixes.c.seq, fixes.c.packed_state).where(fixes.c.target_id == target)).all()
        for seq, packed in rows:
            if packed is None:
                continue
            text = json.dumps(TrackState.from_bytes(bytes(packed)).to_dict())
            mine = (fixes.c.target_id == target, fixes.c.seq == seq)
            conn.execute(update(fixes).where(*mine).values(state=text, packed_state=None))


def unstated(engine, target: str) -> None:
    with engine.begin() as conn:
        mine = (fixes.c.target_id == target, fixes.c.kind == "raw")
        conn.execute(update(fixes).where(*mine).values(noise=None, noise_floor=None, depth=None, depth_std=None))


def bare(engine, target: str) -> None:
    """Rows in revision 0001's shape: no cov, mode probability, state, reading nor noise; the target's state
    per axis; the newest fixes' JSON without cov nor mode probability; and one filtered fix with no velocity."""
    with engine.begin() as conn:
        added = ("cov", "mode_probability", "state", "packed_state", "ex", "ey", "ez")
        added += ("noise", "noise_floor", "depth", "depth_std")
        conn.execute(update(fixes).where(fixes.c.target_id == target).values({name: None for name in added}))
        first = conn.execute(
            select(fixes.c.seq).where(fixes.c.target_id == target, fixes.c.kind == "filtered").order_by(fixes.c.t)
        ).first()
        assert first is not None
        no_velocity = {name: None for name in ("vx", "vy", "vz", "svx", "svy", "svz")}
        conn.execute(update(fixes).where(fixes.c.target_id == target, fixes.c.seq == first.seq).values(no_velocity))
        row = conn.execute(select(targets).where(targets.c.id == target)).one()
        state = TrackState.from_dict(json.loads(row.filter_state))
        mean, cov = state.merged()
        per_axis = [[cov[a, a], cov[a, a + 3], cov[a + 3, a + 3]] for a in range(3)]
        former = {"t": state.t, "position": mean[:3].tolist(), "velocity": mean[3:].tolist()}
        former |= {"covariance": np.array(per_axis).tolist(), "rejected": state.rejected}
        newest = {}
        for name in ("last_filtered", "last_raw"):
            fix = json.loads(getattr(row, name))
            fix.pop("cov", None)
            fix.pop("mode_probability", None)
            newest[name] = json.dumps(fix)
        values = {"filter_state": json.dumps(former), **newest}
        conn.execute(update(targets).where(targets.c.id == target).values(values))


def dump(engine) -> dict:
    out = {}
    with engine.connect() as conn:
        for name, table in TABLES.items():
            rows = []
            for row in conn.execute(select(table)).mappings():
                values = dict(row)
                for column in BINARY & set(values):
                    if values[column] is not None:
                        values[column] = base64.b64encode(bytes(values[column])).decode()
                rows.append(values)
            out[name] = rows
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", type=Path, default=HERE.parents[2] / "models", help="the bundles' root")
    parser.add_argument("--out", type=Path, default=HERE / "store_0004.json")
    args = parser.parse_args()
    assert migrate.head() == "0004", "run it with the code of commit 5df546b (see the docstring)"
    work = Path(tempfile.mkdtemp())
    written, shaped = f"sqlite:///{work}/written.sqlite3", f"sqlite:///{work}/shaped.sqlite3"

    with client(args.models, written) as http:
        for target, (offset, stated, _) in TARGETS.items():
            for batch in batches(offset, stated):
                post(http, target, batch)
        as_written = {target: answers(http, target) for target in TARGETS}
    shutil.copy(work / "written.sqlite3", work / "shaped.sqlite3")
    engine = create_engine(shaped)
    as_json_states(engine, "auv-json")
    as_json_states(engine, "auv-unstated")
    unstated(engine, "auv-unstated")
    bare(engine, "auv-bare")
    rows = dump(engine)
    engine.dispose()

    fixture: dict = {"commit": "5df546b", "revision": "0004", "targets": {}, "rows": rows}
    with client(args.models, shaped) as http:
        for target in TARGETS:
            fixture["targets"][target] = {"answers": answers(http, target)}
            if target != "auv-bare":  # what a store of that code answers whatever its rows' shape
                assert fixture["targets"][target]["answers"] == as_written[target], target
        batch = after(TARGETS["auv-bare"][0], rerun=False)
        bare_after = {"batch": batch, "answer": post(http, "auv-bare", batch), "answers": answers(http, "auv-bare")}
    with client(args.models, written) as http:
        for target, (offset, _, rerun) in TARGETS.items():
            if target == "auv-bare":
                fixture["targets"][target]["after"] = bare_after
                continue
            batch = after(offset, rerun)
            answer = post(http, target, batch)
            assert any(f["t"] == 106.5 and "late" not in f["flags"] for f in answer["fixes"]), "no rerun"
            fixture["targets"][target]["after"] = {"batch": batch, "answer": answer, "answers": answers(http, target)}
    shutil.rmtree(work)
    args.out.write_text(json.dumps(fixture, indent=None, separators=(",", ":")) + "\n")
    print(f"{args.out}: {sum(len(r) for r in rows.values())} rows, {args.out.stat().st_size} bytes")


if __name__ == "__main__":
    main()
