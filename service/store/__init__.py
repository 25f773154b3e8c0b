"""Where targets and their fixes live: SQLAlchemy Core over SQLite or PostgreSQL.

SQLite (a file, WAL journal, fsync on every commit) is the embedded default;
PostgreSQL (psycopg 3) is for deployments that share one store between
replicas. The schema is Alembic's (efiln.service.migrate): brought up to date
on first contact, or by `efiln db upgrade` once per deployment.

The store is a repository: it reads and writes rows, and knows nothing of
what goes into them (tables.py: the tables and the store's faults; rows.py: a
fix as a row and the write path's driver SQL; writer.py: SQLite's group
commit; heads.py: the heads a sole writer keeps; aiding.py: a target's aiding samples;
repository.py: the Store).
"""

from efiln.service.store.aiding import SAMPLE_COLUMNS, Sample
from efiln.service.store.repository import Batch, Head, Since, Store
from efiln.service.store.rows import FILTERED_COLUMNS, INSERT_CHUNK, RAW_COLUMNS
from efiln.service.store.tables import (
    UNAVAILABLE,
    StoreUnavailable,
    TargetMoved,
    UnknownTarget,
    aiding_samples,
    fixes,
    metadata,
    schema_info,
    targets,
)

__all__ = [
    "FILTERED_COLUMNS",
    "INSERT_CHUNK",
    "RAW_COLUMNS",
    "SAMPLE_COLUMNS",
    "UNAVAILABLE",
    "Batch",
    "Head",
    "Sample",
    "Since",
    "Store",
    "StoreUnavailable",
    "TargetMoved",
    "UnknownTarget",
    "aiding_samples",
    "fixes",
    "metadata",
    "schema_info",
    "targets",
]
