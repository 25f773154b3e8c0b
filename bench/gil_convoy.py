"""A batch's insert into the SQLite store, alone and beside a busy Python thread.

    python bench/gil_convoy.py [--batches 40]

First, what binding one value costs the driver, by its type: 200 rows of 4
values into a bare table, against the same rows with 2 of the 4 as NULL
literals.

The sqlite3 driver releases the GIL around each statement it steps and takes it
back after. Beside a thread running Python, taking it back waits (up to the
switch interval, 5 ms): per row with `executemany`, once per statement with one
insert of many rows. And it binds a None (like a bool or bytes) only after
looking for an adapter for its type, holding the GIL: the store's insert writes
the columns a kind of fix never has, and a raw fix's missing depth, as NULL
literals instead, in_domain as 0 or 1, and a packed state as a bytearray. All three write
the same 200 rows (a batch of 100 readings: raw and filtered fixes, the store's
own columns and widths) into the store's own schema, committing each batch,
side by side in one run.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sqlite3
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from efiln.service.fixes import Fix  # noqa: E402
from efiln.service.store import BOUND, KIND_OF, ROW_COLUMNS, Store, _driver_sql, _row  # noqa: E402

ROWS = 200
NAN = float("nan")


def batch(k: int, rng: np.random.Generator) -> list[tuple[str, tuple]]:
    """Target t{k % 8}'s batch k: 100 raw fixes and 100 filtered, as `_row` lays them out for the store's insert."""
    out = []
    for i in range(ROWS):
        raw = i < ROWS // 2
        cov = (rng.normal(size=(3, 3)) * 0.1).tolist()
        fix = Fix("raw" if raw else "filtered", 1e9 + k * 10 + (i % 100) * 0.1, rng.normal(size=3).tolist(),
                  rng.random(3).tolist(), 1e-3, True, (), "efiln@3",
                  None if raw else rng.normal(size=3).tolist(), None if raw else rng.random(3).tolist(),
                  k * ROWS + i + 1, cov, None if raw else 0.1, rng.normal(size=3).tolist() if raw else None,
                  None if raw else os.urandom(712), [0.05, 0.0, NAN, NAN] if raw else None)  # fmt: skip
        out.append(_row(f"t{k % 8}", fix, time.time()))
    return out  # (shape, values) a row


def binding(db: sqlite3.Connection, reps: int = 300) -> None:
    """Microseconds a bound value of each type adds to a 200-row insert of 4 columns, over 4 floats."""
    db.execute("CREATE TABLE bare (a, b, c, d)")
    blob = os.urandom(712)
    cases = {  # the row's template and its bound values
        "4 floats": ("(?, ?, ?, ?)", (1.0, 2.0, 3.0, 4.0)),
        "2 floats, 2 None": ("(?, ?, ?, ?)", (1.0, 2.0, None, None)),
        "2 floats, 2 NULL literals": ("(?, ?, NULL, NULL)", (1.0, 2.0)),
        "3 floats, a bool": ("(?, ?, ?, ?)", (1.0, 2.0, 3.0, True)),
        "3 floats, 712 bytes": ("(?, ?, ?, ?)", (1.0, 2.0, 3.0, blob)),
        "3 floats, 712 as a bytearray": ("(?, ?, ?, ?)", (1.0, 2.0, 3.0, bytearray(blob))),
    }
    times = {}
    for name, (template, row) in cases.items():
        statement, values = "INSERT INTO bare VALUES " + ", ".join([template] * ROWS), row * ROWS
        spans = []
        for _ in range(reps):
            db.execute("BEGIN")
            start = time.perf_counter()
            db.execute(statement, values)
            spans.append(time.perf_counter() - start)
            db.execute("ROLLBACK")
        times[name] = statistics.median(spans) * 1e6
    print(f"binding, us per insert of {ROWS} rows (median of {reps}):")
    for name, us in times.items():
        print(f"  {name:30s} {us:7.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    tmp = Path(tempfile.mkdtemp(prefix="efiln-convoy-"))
    path = tmp / "store.sqlite3"
    Store(f"sqlite:///{path}").ensure_schema()
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    for pragma in ("journal_mode=WAL", "synchronous=FULL", "foreign_keys=ON"):
        db.execute(f"PRAGMA {pragma}")
    binding(db)
    targets = [(f"t{k}",) for k in range(8)]
    db.executemany("INSERT INTO efiln_targets (id, raw_count, last_seq) VALUES (?, 0, 0)", targets)
    one = "(" + ", ".join("?" * len(ROW_COLUMNS)) + ")"
    head = f"INSERT INTO efiln_fixes ({', '.join(ROW_COLUMNS)}) VALUES "
    batches = iter(batch(k, rng) for k in range(8 * args.batches))

    def every_column(rows):  # each row as all columns, None where its kind has none (before `_row` left them out)
        named = [dict(zip(BOUND[shape], r, strict=True)) | {"kind": KIND_OF[shape]} for shape, r in rows]
        return [tuple(row.get(c) for c in ROW_COLUMNS) for row in named]

    def executemany(rows, full):
        db.executemany(head + one, full)

    def multirow(rows, full):
        db.execute(head + ", ".join([one] * len(full)), tuple(v for row in full for v in row))

    def store_insert(rows, full):
        runs = tuple((shape, len(list(group))) for shape, group in itertools.groupby(shape for shape, _ in rows))
        db.execute(_driver_sql("qmark", False).insert_fixes(runs), tuple(v for _, r in rows for v in r))

    busy = threading.Event()

    def spin() -> None:
        while busy.is_set():
            pass

    def run(insert, beside: bool) -> float:
        work = [(rows, every_column(rows)) for rows in (next(batches) for _ in range(args.batches))]
        spinner = threading.Thread(target=spin)
        if beside:
            busy.set()
            spinner.start()
        start = time.perf_counter()
        for rows, full in work:
            db.execute("BEGIN IMMEDIATE")
            insert(rows, full)
            db.execute("COMMIT")
        elapsed = (time.perf_counter() - start) / args.batches
        busy.clear()
        if beside:
            spinner.join()
        return elapsed * 1e3

    print(f"SQLite {sqlite3.sqlite_version}, {ROWS} rows a batch, ms per batch (insert + commit), "
          f"switch interval {sys.getswitchinterval() * 1e3:g} ms")  # fmt: skip
    variants = (("executemany", executemany), ("one statement", multirow), ("+ NULL literals", store_insert))
    for name, insert in variants:
        alone, beside = run(insert, False), run(insert, True)
        print(f"  {name:15s} alone {alone:7.2f}   beside a busy thread {beside:7.2f}   ({beside / alone:.1f}x)")


if __name__ == "__main__":
    main()
