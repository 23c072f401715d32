#!/usr/bin/env bash
# A one-node SLURM cluster on this machine, for tests/test_slurm.py (`make test-cluster`).
#
# As root: installs Debian's slurm-wlm and munge (apt-get) if they are missing, writes a one-node
# /etc/slurm/slurm.conf for this host (its CPUs and memory; no cgroups: proctrack/linuxproc,
# task/none; no accounting), starts munged, slurmctld and slurmd, and waits until `sinfo` shows
# the node idle. Their process ids go to $STATE/pids, which tests/cluster/slurm-down.sh stops.
#
#   STATE=/tmp/beta-rl-slurm   where the daemons keep their state, logs and pid files
#   PARTITION=debug            the partition's name (the default one)
#   MAX_TIME=10                its time limit in minutes: jobs are short here
set -euo pipefail

STATE=${STATE:-/tmp/beta-rl-slurm}
PARTITION=${PARTITION:-debug}
MAX_TIME=${MAX_TIME:-10}
CONF=/etc/slurm/slurm.conf

if [ "$(id -u)" -ne 0 ]; then
    echo "slurm-up.sh: run as root (it installs packages and starts the SLURM daemons)" >&2
    exit 1
fi
if [ -s "$STATE/pids" ]; then
    echo "slurm-up.sh: $STATE/pids exists: run tests/cluster/slurm-down.sh first" >&2
    exit 1
fi
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q slurm-wlm munge
fi

HOST=$(hostname -s)
CPUS=$(nproc)
MEM_MB=$(awk '/MemTotal/ {print int($2 / 1024 * 0.9)}' /proc/meminfo)  # 10% left to the OS
rm -rf "$STATE"
mkdir -p "$STATE/ctld" "$STATE/spool" "$STATE/log" /etc/slurm

cat >"$CONF" <<EOF
# Written by beta-rl's tests/cluster/slurm-up.sh: a one-node test cluster on $HOST.
ClusterName=betarl
SlurmctldHost=$HOST
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
# A requeued job may start again this many seconds later (the default, 120, slows the test).
AuthInfo=cred_expire=10
StateSaveLocation=$STATE/ctld
SlurmdSpoolDir=$STATE/spool
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
# No cgroups on these machines: processes are tracked by their parent ids, tasks not bound.
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
# Cores are the consumable resource; memory is only checked against the request.
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
# No accounting (no slurmdbd): sacct answers with an error, which submitit logs and bypasses.
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
# A job's processes get SIGTERM, then SIGKILL this many seconds later (preemption, requeue,
# scancel, the time limit): beta-rl's graceful stop must checkpoint within it.
KillWait=30
ReturnToService=2
SchedulerParameters=batch_sched_delay=1
MinJobAge=600
NodeName=$HOST CPUs=$CPUS RealMemory=$MEM_MB State=UNKNOWN
PartitionName=$PARTITION Nodes=$HOST Default=YES MaxTime=$MAX_TIME State=UP
EOF

# munged refuses to run as root unless forced; its socket directory is made here.
mkdir -p /run/munge /var/lib/munge /var/log/munge
chown munge:munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null || true
[ -s /etc/munge/munge.key ] || mungekey --create --keyfile=/etc/munge/munge.key
munged --force --pid-file="$STATE/munged.pid" --log-file="$STATE/log/munged.log"
slurmctld
slurmd

for _ in $(seq 1 50); do  # the pid files appear once each daemon has started
    [ -s "$STATE/munged.pid" ] && [ -s "$STATE/slurmctld.pid" ] && [ -s "$STATE/slurmd.pid" ] && break
    sleep 0.2
done
for name in munged slurmctld slurmd; do
    echo "$name $(cat "$STATE/$name.pid")" >>"$STATE/pids"
done

for _ in $(seq 1 60); do
    state=$(sinfo -h -n "$HOST" -o %T 2>/dev/null || true)
    if [ "$state" = "idle" ]; then
        echo "slurm-up.sh: node $HOST idle in partition $PARTITION ($CPUS CPUs, ${MEM_MB} MB); state in $STATE"
        exit 0
    fi
    sleep 1
done
echo "slurm-up.sh: the node did not come up idle (state: ${state:-none}); logs in $STATE/log" >&2
tail -n 20 "$STATE/log/slurmctld.log" "$STATE/log/slurmd.log" >&2 || true
exit 1
