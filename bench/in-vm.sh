#!/bin/bash
# Run a benchmark on a real SocketCAN vcan0 inside the VM of ../shared/vcan-vm (this machine's kernel has none):
#   bash bench/in-vm.sh bench/bench_monitor.py [ARGS...]
# Load and flood benchmarks run here or on python-can's virtual bus, never on udp_multicast. The VM image is the one
# .ci/vcan-tests builds (~/.cache/vimu-vcan-vm, with the node's dependencies); build it first with `make test-vcan`.
set -euo pipefail
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
SHARED=$(cd "$REPO/.." && pwd)/shared/vcan-vm
W=${VIMU_VM_DIR:-$HOME/.cache/vimu-vcan-vm}
if [ ! -f "$W/rootfs.img" ]; then
  echo "bench/in-vm.sh: no VM image in $W: run 'make test-vcan' once to build it" >&2
  exit 1
fi
[ $# -ge 1 ] || { echo "usage: bash bench/in-vm.sh BENCH.py [ARGS...]" >&2; exit 2; }
CMD="PYTHONDONTWRITEBYTECODE=1 PYTHONPATH=$REPO python3 $*"
VM_SHARE=$REPO VM_SHARE_RO=1 W=$W "$SHARED/run_in_vm.sh" "$CMD"
