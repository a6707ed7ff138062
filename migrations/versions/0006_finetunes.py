"""Fine-tune runs, schedules and their firings (unique per schedule and slot); job labels.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-22
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("labels", sa.JSON(), nullable=False, server_default=sa.text("'[]'"))
        )
    op.create_table(
        "finetune_schedules",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("tenant_id", sa.String(length=32), nullable=False),
        sa.Column("cron", sa.String(length=256), nullable=True),
        sa.Column("every_s", sa.Integer(), nullable=True),
        sa.Column("on_new_demos", sa.Integer(), nullable=True),
        sa.Column("template", sa.JSON(), nullable=False),
        sa.Column("enabled", sa.Boolean(), nullable=False),
        sa.Column("anchor_at", TS, nullable=False),
        sa.Column("next_fire_at", TS, nullable=True),
        sa.Column("last_fired_at", TS, nullable=True),
        sa.Column("last_slot", TS, nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.ForeignKeyConstraint(
            ["tenant_id"],
            ["tenants.id"],
            name=op.f("fk_finetune_schedules_tenant_id_tenants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_finetune_schedules")),
    )
    op.create_index(
        op.f("ix_finetune_schedules_tenant_id"), "finetune_schedules", ["tenant_id"]
    )
    op.create_index(
        op.f("ix_finetune_schedules_next_fire_at"), "finetune_schedules", ["next_fire_at"]
    )
    op.create_table(
        "finetune_runs",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("tenant_id", sa.String(length=32), nullable=False),
        sa.Column("schedule_id", sa.String(length=32), nullable=True),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("dataset_job_ids", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("checkpoints", sa.JSON(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("cancel_requested", sa.Boolean(), nullable=False),
        sa.Column("worker_id", sa.String(length=256), nullable=True),
        sa.Column("lease_expires_at", TS, nullable=True),
        sa.Column("device", sa.String(length=16), nullable=True),
        sa.Column("machine_s", sa.Float(), nullable=False),
        sa.Column("gpu_s", sa.Float(), nullable=False),
        sa.Column("costs", sa.JSON(), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("updated_at", TS, nullable=False),
        sa.Column("started_at", TS, nullable=True),
        sa.Column("finished_at", TS, nullable=True),
        sa.ForeignKeyConstraint(
            ["tenant_id"],
            ["tenants.id"],
            name=op.f("fk_finetune_runs_tenant_id_tenants"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["schedule_id"],
            ["finetune_schedules.id"],
            name=op.f("fk_finetune_runs_schedule_id_finetune_schedules"),
            ondelete="SET NULL",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_finetune_runs")),
    )
    op.create_index(op.f("ix_finetune_runs_schedule_id"), "finetune_runs", ["schedule_id"])
    op.create_index(
        "ix_finetune_runs_tenant_created", "finetune_runs", ["tenant_id", "created_at"]
    )
    op.create_index(
        "ix_finetune_runs_status_lease", "finetune_runs", ["status", "lease_expires_at"]
    )
    op.create_table(
        "finetune_firings",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("schedule_id", sa.String(length=32), nullable=False),
        sa.Column("slot", TS, nullable=False),
        sa.Column("run_id", sa.String(length=32), nullable=True),
        sa.Column("skipped", sa.Text(), nullable=True),
        sa.Column("fired_at", TS, nullable=False),
        sa.Column("fired_by", sa.String(length=256), nullable=False),
        sa.ForeignKeyConstraint(
            ["schedule_id"],
            ["finetune_schedules.id"],
            name=op.f("fk_finetune_firings_schedule_id_finetune_schedules"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_finetune_firings")),
        sa.UniqueConstraint("schedule_id", "slot", name="uq_finetune_firings_schedule_slot"),
    )


def downgrade() -> None:
    op.drop_table("finetune_firings")
    op.drop_index("ix_finetune_runs_status_lease", table_name="finetune_runs")
    op.drop_index("ix_finetune_runs_tenant_created", table_name="finetune_runs")
    op.drop_index(op.f("ix_finetune_runs_schedule_id"), table_name="finetune_runs")
    op.drop_table("finetune_runs")
    op.drop_index(op.f("ix_finetune_schedules_next_fire_at"), table_name="finetune_schedules")
    op.drop_index(op.f("ix_finetune_schedules_tenant_id"), table_name="finetune_schedules")
    op.drop_table("finetune_schedules")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("labels")
