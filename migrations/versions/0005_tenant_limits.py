"""Tenant limits (per-tenant overrides of the quota defaults) and held shards (stages.ready_at).

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-21
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "tenant_limits",
        sa.Column("tenant_id", sa.String(length=32), nullable=False),
        sa.Column("demos_per_job", sa.Integer(), nullable=True),
        sa.Column("shards_per_job", sa.Integer(), nullable=True),
        sa.Column("running_jobs", sa.Integer(), nullable=True),
        sa.Column("queued_shards", sa.Integer(), nullable=True),
        sa.Column("machine_s_per_day", sa.Float(), nullable=True),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["tenant_id"],
            ["tenants.id"],
            name=op.f("fk_tenant_limits_tenant_id_tenants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("tenant_id", name=op.f("pk_tenant_limits")),
    )
    with op.batch_alter_table("stages", schema=None) as batch_op:
        batch_op.add_column(sa.Column("ready_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.create_index("ix_stages_queue_state", ["queue", "state"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("stages", schema=None) as batch_op:
        batch_op.drop_index("ix_stages_queue_state")
        batch_op.drop_column("ready_at")
    op.drop_table("tenant_limits")
