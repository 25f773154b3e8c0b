"""The ingest's small parts, each timed alone beside what it replaced (the seventh pass).

    python bench/ingest_micro.py [--repeats 5]

Each line: microseconds a call, the best of `--repeats` runs, the code of
this checkout against the way it was done before (written out here, so both
run in one process on the same inputs, side by side): the network's tanh,
the clamp test of the filter's covariances, a savepoint a write in the group
commit, the filter state's JSON, and a batch's values binding (the types the
sqlite3 driver adapts). Inputs are a batch's sizes: 100 readings, 200 rows.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import sys
import tempfile
import timeit
from pathlib import Path

import numpy as np
import orjson

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from efiln import network, tracking  # noqa: E402
from efiln.service.store import Store, _execute, _state_json  # noqa: E402


def best(fn, number: int, repeats: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeats)) / number * 1e6


def minors_in_numpy(r: np.ndarray, shift: float, sign: float = 1.0) -> np.ndarray:
    """The clamp test as it was: leading minors in numpy, the determinant by LU."""
    if np.isinf(shift):
        return np.full(len(r), sign * shift < 0)
    a = sign * (r - shift * np.eye(3))
    m1, m2 = a[:, 0, 0], a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
    return (m1 > 0) & (m2 > 0) & (np.linalg.det(a) > 0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    n, rng = args.repeats, np.random.default_rng(0)
    rows: list[tuple[str, float, float]] = []

    # The amortized head's three 64-wide hidden layers on 100 readings.
    x = rng.normal(size=(100, 9))
    layers = [
        (rng.normal(size=(9, 64)) / 3, rng.normal(size=64)),
        *[(rng.normal(size=(64, 64)) / 8, rng.normal(size=64))] * 2,
    ]
    layers.append((rng.normal(size=(64, 3)) / 8, rng.normal(size=3)))
    rows.append(("network, 100 readings (tanh by exp / np.tanh)",
                 best(lambda: network.mlp(x, layers, network.tanh), 500, n),
                 best(lambda: network.mlp(x, layers, np.tanh), 500, n)))  # fmt: skip

    # The filter's covariances clamped, 100 of them.
    a = rng.normal(size=(100, 3, 3))
    covs = a @ np.swapaxes(a, 1, 2) + np.eye(3)
    floor, ceiling = 0.001**2, 50.0**2
    out = np.empty(100, dtype=np.bool_)
    tracking._near_bounds(covs, floor, ceiling, out)

    def compiled() -> None:
        tracking._near_bounds(covs, floor, ceiling, out)

    def in_numpy() -> np.ndarray:
        return ~(minors_in_numpy(covs, floor) & minors_in_numpy(covs, ceiling, -1))

    assert (in_numpy() == out).all()
    rows.append(("clamp test, 100 covariances (compiled / numpy)", best(compiled, 5000, n), best(in_numpy, 5000, n)))

    # A savepoint a write of the group commit, on the driver / SQLAlchemy's begin_nested.
    store = Store(f"sqlite:///{tempfile.mkdtemp(prefix='efiln-micro-')}/store.sqlite3")
    store.ensure_schema()
    with store.engine.connect().execution_options(write=True) as conn, conn.begin():

        def driver() -> None:
            _execute(conn, "SAVEPOINT w", ())
            _execute(conn, "RELEASE w", ())

        def nested() -> None:
            with conn.begin_nested():
                pass

        rows.append(("savepoint and release (driver / begin_nested)", best(driver, 2000, n), best(nested, 2000, n)))
    store.dispose()

    # The filter state's JSON, written and read back (orjson / json).
    state = tracking.TrackState(
        1765600000.1, rng.normal(size=(2, 6)), rng.normal(size=(2, 6, 6)), np.array([0.3, 0.7]), 0, ()
    ).to_dict()
    text = json.dumps(state)
    rows.append(("filter state JSON, dump + load (orjson / json)",
                 best(lambda: orjson.loads(_state_json(state)), 5000, n),
                 best(lambda: json.loads(json.dumps(state)), 5000, n)))  # fmt: skip
    assert orjson.loads(_state_json(state)) == json.loads(text) == state

    # Binding 200 values of a type into one insert (the driver's fast types / those it adapts).
    db = sqlite3.connect(":memory:", isolation_level=None)
    db.execute("CREATE TABLE t (a)")
    insert = "INSERT INTO t VALUES " + ", ".join(["(?)"] * 200)
    for fast, slow, what in ((1, True, "int / bool"), (bytearray(712), bytes(712), "bytearray / bytes")):
        rows.append((f"insert of 200 values ({what})", best(lambda v=fast: db.execute(insert, (v,) * 200), 300, n),
                     best(lambda v=slow: db.execute(insert, (v,) * 200), 300, n)))  # fmt: skip
    literal = "INSERT INTO t VALUES " + ", ".join(["(NULL)"] * 200)
    rows.append(("insert of 200 NULLs (literal / bound None)", best(lambda: db.execute(literal), 300, n),
                 best(lambda: db.execute(insert, (None,) * 200), 300, n)))  # fmt: skip

    print(f"{'part':52s} {'now us':>9s} {'before us':>10s} {'ratio':>6s}")
    for label, now, before in rows:
        print(f"{label:52s} {now:9.1f} {before:10.1f} {before / now:6.2f}")


if __name__ == "__main__":
    main()
