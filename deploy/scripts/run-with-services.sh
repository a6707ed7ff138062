#!/usr/bin/env bash
# Runs a command with throw-away Postgres, Redis and MinIO on loopback (migrated), then stops
# them. The command's exit status is kept.
set -euo pipefail
cd "$(dirname "$0")/../.."
dir=$(mktemp -d /tmp/dream-services.XXXXXX)
stop() { deploy/scripts/services.sh stop "$dir" >&2 || true; }
trap stop EXIT
eval "$(deploy/scripts/services.sh start "$dir")"
.venv/bin/dream db upgrade
set +e
"$@"
rc=$?
set -e
exit $rc
