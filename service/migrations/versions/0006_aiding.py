"""The targets' aiding stream: the autopilot's attitude and depth, sample by sample.

Upgrade: a table efiln_aiding, one row a target and time (key (target_id, t): a later sample at the same t
replaces the earlier one, whole). A row holds the attitude as a normalized quaternion [w, x, y, z] (NED to
body; NULL: the sample states none), its std in degrees per roll / pitch / yaw (NULL: the setting's default,
read when the sample is used), and the local z in m with its std (NULL: no depth; the default std). The
service keeps a target's samples for its reorder window and the aiding reach behind the newest
(efiln.service.aiding); no foreign key: samples may come before the target's first fix.

Downgrade (to 0005): the table is dropped, and its samples with it (0005's code reads none).

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

FLOAT = sa.Float(53)
VALUES = ("qw", "qx", "qy", "qz", "roll_std", "pitch_std", "yaw_std", "z", "z_std")


def upgrade() -> None:
    if sa.inspect(op.get_bind()).has_table("efiln_aiding"):  # sqlite3 may have committed it on a run that failed
        return
    op.create_table(
        "efiln_aiding",
        sa.Column("target_id", sa.String(128), primary_key=True),
        sa.Column("t", FLOAT, primary_key=True),
        *(sa.Column(name, FLOAT, nullable=True) for name in VALUES),
    )


def downgrade() -> None:
    op.drop_table("efiln_aiding")
