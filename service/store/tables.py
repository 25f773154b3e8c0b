"""The store's tables (SQLAlchemy Core, the schema Alembic's newest revision makes) and its faults."""

from __future__ import annotations

from sqlalchemy import (
    BigInteger,
    Boolean,
    Column,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
)
from sqlalchemy.exc import InterfaceError, InternalError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

# Faults of the database or the way to it, not of the request: 503, retry later.
# (InternalError: e.g. a read-only standby after a failover; PoolTimeout: every
# connection busy.)
UNAVAILABLE = (OperationalError, InterfaceError, InternalError, PoolTimeout)


class StoreUnavailable(RuntimeError):
    """The database cannot be reached (503 with Retry-After)."""


class UnknownTarget(LookupError):
    """No fixes were ever stored for that target (404)."""


class TargetMoved(RuntimeError):
    """A commit found the target's last_seq moved past the one its batch was made from: another writer
    stored the target in between, and nothing of this batch was written."""


metadata = MetaData()

targets = Table(
    "efiln_targets",
    metadata,
    Column("id", String(128), primary_key=True),
    Column("raw_count", Integer, nullable=False),
    Column("state", LargeBinary, nullable=True),  # the filter state after the newest filtered fix, packed
    Column("last_filtered", Text, nullable=True),  # the newest filtered Fix as JSON
    Column("last_raw", Text, nullable=True),  # the raw Fix with the largest t
    Column("last_seq", BigInteger, nullable=False),  # the target's newest fix of either kind
)

fixes = Table(
    "efiln_fixes",
    metadata,
    # The key is also the track's index: a page is one range of (target, kind, seq).
    Column("target_id", String(128), ForeignKey(targets.c.id), primary_key=True),
    Column("kind", String(8), primary_key=True),  # raw | filtered
    Column("seq", BigInteger, primary_key=True, autoincrement=False),  # per target, across kinds: 1, 2, 3 ...
    Column("t", Float(53), nullable=False),
    Column("x", Float(53), nullable=False),
    Column("y", Float(53), nullable=False),
    Column("z", Float(53), nullable=False),
    Column("sx", Float(53), nullable=False),
    Column("sy", Float(53), nullable=False),
    Column("sz", Float(53), nullable=False),
    Column("vx", Float(53)),  # filtered: velocity and its std
    Column("vy", Float(53)),
    Column("vz", Float(53)),
    Column("svx", Float(53)),
    Column("svy", Float(53)),
    Column("svz", Float(53)),
    Column("residual", Float(53), nullable=False),
    Column("in_domain", Boolean, nullable=False),
    Column("flags", Text, nullable=False),  # comma-separated
    Column("model", String(160), nullable=False),
    Column("received", Float(53), nullable=False),  # server clock at ingest
    Column("cov", Text),  # 3x3 position covariance as JSON (raw: the one the filter was fed)
    Column("mode_probability", Float(53)),  # filtered
    Column("ex", Float(53)),  # raw: the reading, V/m (a rerun's residuals); NULL: localized from no reading
    Column("ey", Float(53)),
    Column("ez", Float(53)),
    Column("noise", Float(53)),  # raw, with a reading: its noise as stated and its measured depth (a rerun's input)
    Column("noise_floor", Float(53)),
    Column("depth", Float(53)),  # NULL: no depth measured
    Column("depth_std", Float(53)),
    Column("state", LargeBinary),  # filtered: the filter state after it, packed (a rerun's or the smoother's start)
    UniqueConstraint("target_id", "kind", "t", name="uq_efiln_fix_time"),
)

# The autopilot's attitude and depth for a target's body-frame readings (revision 0006), kept for the reorder
# window behind the newest. The key: a later sample at the same t replaces the earlier one, whole.
aiding_samples = Table(
    "efiln_aiding",
    metadata,
    Column("target_id", String(128), primary_key=True),  # no foreign key: samples may come before any fix
    Column("t", Float(53), primary_key=True),
    Column("qw", Float(53)),  # the attitude NED -> body, normalized; NULL: the sample states none
    Column("qx", Float(53)),
    Column("qy", Float(53)),
    Column("qz", Float(53)),
    Column("roll_std", Float(53)),  # deg; NULL: the setting's default where the sample is used
    Column("pitch_std", Float(53)),
    Column("yaw_std", Float(53)),
    Column("z", Float(53)),  # local z, m; NULL: no depth
    Column("z_std", Float(53)),  # NULL: the default
)

# Written once by the first migration; services from before migrations read it.
schema_info = Table("efiln_schema", metadata, Column("version", Integer, nullable=False))
