#!/usr/bin/env bash
# The live cost in the vcan tier: bench/live_cost.py --bus vcan inside tests/vcan/run (a qemu VM
# with a real vcan0 where the kernel has none), with the VM's slowdown stated: the same
# pure-python loop timed on the host first, then in the guest.
#
#   bench/live_cost_vm.sh [live_cost.py options, e.g. --duration-s 60]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
PY=${PY:-.venv/bin/python}
"$PY" bench/live_cost.py --prepare "$@"  # the drive, simulated on the host (the guest shares /tmp)
host=$("$PY" bench/live_cost.py --loop-only)
echo "host cpu loop: $host s"
exec tests/vcan/run "$PY" bench/live_cost.py --bus vcan --host-loop-s "$host" "$@"
