#!/usr/bin/env bash
# Stop the test cluster of tests/cluster/slurm-up.sh: slurmd, slurmctld and munged, by the
# process ids that slurm-up.sh recorded in $STATE/pids (no other process is touched).
set -uo pipefail

STATE=${STATE:-/tmp/beta-rl-slurm}
PIDS="$STATE/pids"
if [ ! -s "$PIDS" ]; then
    echo "slurm-down.sh: no $PIDS: nothing to stop"
    exit 0
fi
# The test cluster's jobs first (their job steps outlive slurmd), then slurmd, the controller,
# munge.
if command -v scancel >/dev/null && scancel --state=RUNNING,PENDING,SUSPENDED 2>/dev/null; then
    for _ in $(seq 1 30); do
        [ -z "$(squeue -h 2>/dev/null)" ] && break
        sleep 1
    done
fi
for name in slurmd slurmctld munged; do
    pid=$(awk -v n="$name" '$1 == n {print $2}' "$PIDS")
    [ -n "$pid" ] || continue
    if kill -0 "$pid" 2>/dev/null; then
        kill -TERM "$pid"
        for _ in $(seq 1 50); do
            kill -0 "$pid" 2>/dev/null || break
            sleep 0.2
        done
        kill -0 "$pid" 2>/dev/null && kill -KILL "$pid"
    fi
    echo "slurm-down.sh: stopped $name ($pid)"
done
rm -f "$PIDS"
