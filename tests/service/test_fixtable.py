"""A table of fixes gives what its rows as Fixes give, to the bit: the store's rows, the answers, the Fixes."""

import math

import numpy as np
import orjson
import pytest

from efiln.service import fixes as records
from efiln.service.fixtable import FixTable, answers, cov_texts, last, newest, number
from efiln.service.settings import Settings
from efiln.service.store import rows

MODEL = "efiln@3"


def tables(n: int = 12, seed: int = 0) -> tuple[FixTable, FixTable]:
    """A raw table (some rows with a depth, one out of the domain, one flagged) and a filtered one."""
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.cumsum(rng.uniform(0.05, 0.2, n))
    cov = rng.normal(size=(n, 3, 3))
    cov[1, 0, 2] = math.nan  # a degenerate entry is written as JSON writes NaN
    flags = [(), ("gated",), (), ("not-converged", "gated")] * (n // 4)
    in_domain = rng.random(n) > 0.2
    stated = np.column_stack([np.full(n, 0.05), np.zeros(n), np.full(n, math.nan), np.full(n, math.nan)])
    stated[::3, 2:] = rng.normal(size=(len(stated[::3]), 2))  # a depth, and its std, on every third
    raw = FixTable(
        "raw", MODEL, t, rng.normal(size=(n, 3)), rng.random((n, 3)), rng.random(n), in_domain, flags, cov,
        reading=rng.normal(size=(n, 3)), stated=stated,
    )  # fmt: skip
    filtered = FixTable(
        "filtered", MODEL, t, rng.normal(size=(n, 3)), rng.random((n, 3)), rng.random(n), in_domain, flags,
        rng.normal(size=(n, 6, 6))[:, :3, :3], rng.normal(size=(n, 3)), rng.random((n, 3)), rng.random(n),
        state=rng.normal(size=(n, 89)),
    )  # fmt: skip
    return raw, filtered


@pytest.mark.parametrize("kind", ["raw", "filtered"])
def test_a_tables_rows_are_its_fixes_rows(kind):
    table = dict(zip(("raw", "filtered"), tables(), strict=True))[kind]
    number(table, 41)
    one_by_one = [rows.row("t-1", fix, 5.0) for fix in table.fixes()]
    at_once = rows.table_rows("t-1", table, 5.0)
    assert at_once == one_by_one
    # of the types the driver binds without an adapter, as `row` makes them
    assert {type(v) for _, values in at_once for v in values} <= {str, int, float, bytearray}
    if kind == "raw":
        assert {shape for shape, _ in at_once} == {"raw", "raw_plain"}


@pytest.mark.parametrize("site", [None, "59.91,10.75,35"])
def test_a_tables_answers_are_its_fixes_answers(site):
    settings = Settings(site_origin=site)
    for table in tables():
        number(table, 7)
        assert orjson.dumps(answers(table, settings)) == orjson.dumps(records.answers(table.fixes(), settings))
        assert ("geo" in answers(table, settings)[0]) == (site is not None)


def test_a_table_is_a_sequence_of_fixes_numbered_as_it_is():
    raw, filtered = tables()
    first = raw.one(3)  # one row, before the rest are built
    assert first == raw.fixes()[3] and first is not raw.fixes()[3]
    assert raw.fixes()[3] is raw[3] and list(raw) == raw.fixes() and len(raw) == 12
    assert number(filtered, number(raw, 1)) == 25
    assert [f.seq for f in raw] == list(range(1, 13)) and filtered.one(0).seq == 13
    assert filtered[0].state == filtered.state[0].tobytes()
    assert newest(raw) == max(raw.fixes(), key=lambda f: f.t) and last(filtered) == filtered[-1]
    empty = FixTable("raw", MODEL, np.empty(0), np.empty((0, 3)), np.empty((0, 3)), np.empty(0), np.empty(0, bool),
                     [], np.empty((0, 3, 3)), reading=np.empty((0, 3)), stated=np.empty((0, 4)))  # fmt: skip
    assert newest(empty) is None and last(empty) is None and not empty and rows.table_rows("e", empty, 0.0) == []


def test_cov_texts_are_the_json_of_each_matrix():
    cov = np.random.default_rng(1).normal(size=(50, 3, 3)) * 10.0 ** np.arange(-25, 25).reshape(50, 1, 1)
    cov[7, 1, 1] = math.nan
    assert cov_texts(cov) == [orjson.dumps(m).decode() for m in cov.tolist()]
    assert cov_texts(np.empty((0, 3, 3))) == []
