"""The store as it stood before migrations: targets, fixes and the schema marker.

A database written by the code before Alembic already holds exactly this;
efiln.service.migrate stamps such a database at this revision instead of
running it.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

FLOAT = sa.Float(53)  # double precision on PostgreSQL, REAL on SQLite


def upgrade() -> None:
    op.create_table(
        "efiln_targets",
        sa.Column("id", sa.String(128), primary_key=True),
        sa.Column("raw_count", sa.Integer, nullable=False),
        *(sa.Column(name, sa.Text, nullable=True) for name in ("filter_state", "last_filtered", "last_raw")),
        sa.Column("last_seq", sa.BigInteger, nullable=False),
    )
    required = ("t", "x", "y", "z", "sx", "sy", "sz")
    optional = ("vx", "vy", "vz", "svx", "svy", "svz")
    op.create_table(
        "efiln_fixes",
        sa.Column("target_id", sa.String(128), sa.ForeignKey("efiln_targets.id"), primary_key=True),
        sa.Column("kind", sa.String(8), primary_key=True),
        sa.Column("seq", sa.BigInteger, primary_key=True, autoincrement=False),
        *(sa.Column(name, FLOAT, nullable=False) for name in required),
        *(sa.Column(name, FLOAT) for name in optional),
        sa.Column("residual", FLOAT, nullable=False),
        sa.Column("in_domain", sa.Boolean, nullable=False),
        sa.Column("flags", sa.Text, nullable=False),
        sa.Column("model", sa.String(160), nullable=False),
        sa.Column("received", FLOAT, nullable=False),
        sa.UniqueConstraint("target_id", "kind", "t", name="uq_efiln_fix_time"),
    )
    # Read by services from before migrations: they refuse a store newer than they know.
    marker = op.create_table("efiln_schema", sa.Column("version", sa.Integer, nullable=False))
    op.bulk_insert(marker, [{"version": 1}])


def downgrade() -> None:
    for table in ("efiln_schema", "efiln_fixes", "efiln_targets"):
        op.drop_table(table)
