"""A batch's fixes of one kind as columns: what a fleet's all-new batch is, from the solver to the answer.

A batch that is all new (the common case: readings after the track's newest,
none of them stored) goes from the solver's and the filter's arrays to the
store's rows (store.rows.table_rows) and to its answer (`answers`) without a
`Fix` object per reading: each column becomes a Python list once, shared by
both, and each covariance's JSON is made once, the row's text and the
answer's as it is. Where a step needs fixes one by one (a rerun, a
duplicate, the newest fix kept in the target's row), the table is a
sequence of `Fix`es, built on first use.

The columns are the record: a Fix built from a row is a copy, and only its
seq, handed out by `number`, is kept in step with the table.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import overload

import numpy as np
import orjson

from efiln.service import fixes as records
from efiln.service.fixes import Fix
from efiln.service.settings import Settings
from efiln.solver import valid


@dataclass(eq=False)
class FixTable(Sequence[Fix]):
    """n fixes of one kind, column by column, row i the i-th fix (in time order)."""

    kind: str  # "raw" or "filtered"
    model: str  # name@version of the bundle that localized them all
    t: np.ndarray  # (n,) s
    position: np.ndarray  # (n, 3) m
    std: np.ndarray  # (n, 3) m
    residual: np.ndarray  # (n,)
    in_domain: np.ndarray  # (n,) bool
    flags: list[tuple[str, ...]]
    cov: np.ndarray  # (n, 3, 3) m^2, C-contiguous
    velocity: np.ndarray | None = None  # filtered: (n, 3) m/s
    velocity_std: np.ndarray | None = None
    mode_probability: np.ndarray | None = None  # filtered: (n,)
    reading: np.ndarray | None = None  # raw: (n, 3) V/m, as stored
    stated: np.ndarray | None = None  # raw: (n, 4) [noise, noise_floor, z, z_std], NaN: no depth
    state: np.ndarray | None = None  # filtered: (n, k) each fix's TrackState, packed
    first_seq: int = 0  # row i's seq is first_seq + i once numbered (0: not yet)
    _fixes: list[Fix] | None = field(default=None, repr=False)
    _lists: tuple[list, ...] | None = field(default=None, repr=False)
    _cov_json: list[str] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.cov = np.ascontiguousarray(self.cov, dtype=np.float64)

    def __len__(self) -> int:
        return len(self.t)

    @overload
    def __getitem__(self, i: int) -> Fix: ...

    @overload
    def __getitem__(self, i: slice) -> list[Fix]: ...

    def __getitem__(self, i):
        return self.fixes()[i]

    def __iter__(self) -> Iterator[Fix]:
        return iter(self.fixes())

    def seqs(self) -> Sequence[int]:
        """Each row's seq (0s before `number`)."""
        return range(self.first_seq, self.first_seq + len(self)) if self.first_seq else [0] * len(self)

    def number(self, first: int) -> None:
        """Rows get seq first, first + 1, ... (in the Fixes built so far too)."""
        self.first_seq = first
        if self._fixes is not None:
            for seq, fix in enumerate(self._fixes, start=first):
                fix.seq = seq

    def fixes(self) -> list[Fix]:
        """Every row as a Fix, built once."""
        if self._fixes is None:
            self._fixes = self._build(self.seqs(), *self.lists())
        return self._fixes

    def cov_json(self) -> list[str]:
        """Each row's cov as JSON (the store's text, and the answer's as it is), made once."""
        if self._cov_json is None:
            self._cov_json = cov_texts(self.cov)
        return self._cov_json

    def one(self, i: int) -> Fix:
        """Row i as a Fix of its own, without building the others."""
        if self._fixes is not None:
            return self._fixes[i]
        return self._build([self.seqs()[i]], *([column[i]] for column in self.lists()), rows=slice(i, i + 1))[0]

    def lists(self) -> tuple[list, ...]:
        """The columns as Python lists, made once (rows, answers and Fixes share their values): t,
        position, std, residual, in_domain, flags, then a raw table's reading and stated, a filtered
        one's velocity, velocity_std and mode_probability (its covs go as JSON, `cov_json`, and its states
        stay packed rows)."""
        if self._lists is None:
            common = (
                self.t.tolist(), self.position.tolist(), self.std.tolist(), self.residual.tolist(),
                self.in_domain.tolist(), self.flags,
            )  # fmt: skip
            if self.kind == "raw":
                assert self.reading is not None and self.stated is not None, "a raw row keeps its reading"
                self._lists = (*common, self.reading.tolist(), self.stated.tolist())
            else:
                assert self.velocity is not None and self.velocity_std is not None
                assert self.mode_probability is not None and self.state is not None, "a filtered row keeps its state"
                self._lists = (
                    *common, self.velocity.tolist(), self.velocity_std.tolist(), self.mode_probability.tolist(),
                )  # fmt: skip
        return self._lists

    def _build(self, seqs: Sequence[int], *columns: list, rows: slice = slice(None)) -> list[Fix]:
        model, cov = self.model, self.cov[rows].tolist()
        common, rest = columns[:6], columns[6:]  # `lists`: t ... flags, then the kind's own
        if self.kind == "raw":
            return [
                Fix("raw", t, p, s, r, d, f, model, None, None, seq, c, None, m, None, q)  # positional: cheaper
                for seq, t, p, s, r, d, f, c, m, q in zip(seqs, *common, cov, *rest, strict=True)
            ]
        assert self.state is not None, "a filtered row keeps its state"
        return [
            Fix("filtered", t, p, s, r, d, f, model, v, sv, seq, c, mode, None, state.tobytes())
            for seq, t, p, s, r, d, f, c, v, sv, mode, state in zip(
                seqs, *common, cov, *rest, self.state[rows], strict=True
            )
        ]


def cov_texts(cov: np.ndarray) -> list[str]:
    """Each (3, 3) of cov (n, 3, 3) as JSON, as orjson writes the nested list: one call for them all, cut
    where one matrix ends and the next begins ("]],[[" occurs nowhere else)."""
    if not len(cov):
        return []
    text = orjson.dumps(np.ascontiguousarray(cov, dtype=np.float64), option=orjson.OPT_SERIALIZE_NUMPY).decode()
    return ["[[" + part + "]]" for part in text[3:-3].split("]],[[")]


def number(fixes: Sequence[Fix], first: int) -> int:
    """Hand out seq first, first + 1, ... to `fixes` in order; the next one free."""
    if isinstance(fixes, FixTable):
        fixes.number(first)
    else:
        for seq, fix in enumerate(fixes, start=first):
            fix.seq = seq
    return first + len(fixes)


def newest(fixes: Sequence[Fix]) -> Fix | None:
    """The fix with the largest t (the first of equals), without building a table's others."""
    if isinstance(fixes, FixTable):
        return fixes.one(int(np.argmax(fixes.t))) if len(fixes) else None
    return max(fixes, key=lambda f: f.t, default=None)


def last(fixes: Sequence[Fix]) -> Fix | None:
    """The last fix, without building a table's others."""
    if not len(fixes):
        return None
    return fixes.one(len(fixes) - 1) if isinstance(fixes, FixTable) else fixes[-1]


def answers(fixes: Sequence[Fix], settings: Settings) -> list[dict]:
    """fixes.answers, a table's read column by column: the same answers, key for key."""
    if not isinstance(fixes, FixTable):
        return records.answers(fixes, settings)
    table, model = fixes, fixes.model
    t, position, std, residual, in_domain, flags, *rest = table.lists()
    cov = [orjson.Fragment(text) for text in table.cov_json()]  # written as it is: no float formatted again
    named = {f: list(f) for f in set(flags)}
    ok = valid(table.in_domain, flags, table.std, settings.valid_max_std).tolist()
    columns = (table.seqs(), t, position, std, residual, in_domain, [named[f] for f in flags])
    if table.kind == "raw":
        out = [
            {"seq": q, "t": t, "position": p, "std": s, "residual": r, "in_domain": d, "flags": f, "model": model,
             "cov": c, "valid": v}
            for q, t, p, s, r, d, f, c, v in zip(*columns, cov, ok, strict=True)
        ]  # fmt: skip
    else:
        velocity, velocity_std, mode = rest
        out = [
            {"seq": q, "t": t, "position": p, "std": s, "residual": r, "in_domain": d, "flags": f, "model": model,
             "velocity": u, "velocity_std": su, "mode_probability": m, "cov": c, "valid": v}
            for q, t, p, s, r, d, f, u, su, m, c, v in zip(*columns, velocity, velocity_std, mode, cov, ok, strict=True)
        ]  # fmt: skip
    site = settings.site_for(model)
    if site is not None:
        records.add_geo(out, table.position, site)
    return out
