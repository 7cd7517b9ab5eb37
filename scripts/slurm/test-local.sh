#!/usr/bin/env bash
# Starts a one-node Slurm on localhost (Debian's slurm-wlm and munge, as
# root, no systemd needed), runs a 2-fold cross-validation array through
# crossval.sbatch, merges it with `semapp eval report`, and checks that the
# merged report equals a sequential run's. Not part of `cargo test` (it needs
# root and daemons); run it as:
#
#   sudo SEMAPP=target/debug/semapp scripts/slurm/test-local.sh
#
# It installs slurm-wlm and munge with apt-get when they are missing, and
# stops the daemons it started on exit.
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
SEMAPP="$(realpath "${SEMAPP:-$repo/target/debug/semapp}")"
export SEMAPP
[ "$(id -u)" = 0 ] || { echo "run as root (it starts slurmctld, slurmd and munged)" >&2; exit 2; }
[ -x "$SEMAPP" ] || { echo "$SEMAPP not found: cargo build -p semapp, or set SEMAPP" >&2; exit 2; }
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge
fi
work="$(mktemp -d)"
node="$(hostname -s)"
cleanup() {
    scontrol shutdown >/dev/null 2>&1 || true
    [ -f "$work/munged.pid" ] && kill "$(cat "$work/munged.pid")" 2>/dev/null || true
    rm -rf "$work"
}
trap cleanup EXIT

# munge: a fresh key, the daemon as root.
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
[ -s /etc/munge/munge.key ] || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
chmod 400 /etc/munge/munge.key
munged --force --pid-file="$work/munged.pid"

# slurm: controller and compute daemon on this host.
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
cat > /etc/slurm/slurm.conf <<CONF
ClusterName=semapp-test
SlurmctldHost=$node
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
NodeName=$node NodeAddr=127.0.0.1 CPUs=$(nproc) State=UNKNOWN
PartitionName=test Nodes=$node Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES
CONF
slurmctld -i
slurmd
for _ in $(seq 60); do
    sinfo -h -o %T 2>/dev/null | grep -qE "idle|mix" && break
    sleep 1
done
sinfo

# Two scenes from the built-in example map: two folds.
ex="$repo/examples/tiny"
for name in left right; do
    "$SEMAPP" import map --map "$ex/tiny_colors.png" --shades "$ex/tiny_shades.png" \
        --metres-per-pixel 0.1 --tracks "$ex/tracks.csv" --name "$name" --out "$work/data" >/dev/null
done
models=uniform,class-prior,log-linear
"$SEMAPP" eval crossval --data "$work/data" --models "$models" --val 0 --out "$work/seq" >/dev/null
cd "$work"
sbatch --wait --array=0-1 --cpus-per-task=1 --mem=0 \
    "$repo/scripts/slurm/crossval.sbatch" "$work/data" "$work/array" "$models" -- --val 0
"$SEMAPP" eval report "$work/array"
python3 - "$work/seq/report.json" "$work/array/report.json" <<'PY'
import json, sys
rows = lambda p: [(r["test"], r["method"], r["metrics"]) for r in json.load(open(p))["per_map"]]
seq, arr = rows(sys.argv[1]), rows(sys.argv[2])
assert seq == arr and len(seq) == 6, (seq, arr)
print(f"OK: the 2-task array's merged report equals the sequential one ({len(arr)} results)")
PY
