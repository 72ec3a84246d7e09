#!/usr/bin/env bash
# Checks the C live path's SocketCAN reader on this machine (a Raspberry Pi after install.sh):
# brings up a virtual CAN interface vcan0 (modprobe vcan; ip link add vcan0 type vcan), runs
# the tests marked needs_vcan against the installed companion (tests/test_c_transport_socketcan.py:
# a frame python-can sends, the kernel's stamp, the acceptance filters, a recvmmsg batch of 64,
# the interface taken down), measures how many frames the socket's receive buffer holds, and
# removes vcan0 again if it made it. CI cannot run these (no vcan module there); this can.
# Run from a checkout, as root:
#
#   sudo deploy/check-vcan.sh [--python /opt/companion/venv/bin/python] [--keep]
#
# Options:
#   --python PATH   the interpreter of the installed companion (default
#                   /opt/companion/venv/bin/python); it needs pytest (pip install pytest)
#   --keep          leave vcan0 in place afterwards
#   --dry-run       print every action, change nothing
#
# Exit status: 0 if every needs_vcan test passed (a skip counts as a failure here), else 1;
# 2 for a usage or setup error.
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="/opt/companion/venv/bin/python"
KEEP=0
DRY_RUN=0
IFACE="vcan0"

usage() { sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "${BASH_SOURCE[0]}"; }

die() {
    printf 'check-vcan.sh: error: %s\n' "$*" >&2
    exit 2
}

say() { printf '%s\n' "$*"; }

# print a command, then run it (a dry run only prints it)
run() {
    say "+ $*"
    [[ $DRY_RUN -eq 1 ]] || "$@"
}

while [[ $# -gt 0 ]]; do
    case "$1" in
    --python)
        [[ $# -ge 2 ]] || die "--python needs a path"
        PY="$2"
        shift
        ;;
    --keep) KEEP=1 ;;
    --dry-run) DRY_RUN=1 ;;
    -h | --help)
        usage
        exit 0
        ;;
    *) die "unknown option $1 (try --help)" ;;
    esac
    shift
done

if [[ $DRY_RUN -eq 0 ]]; then
    [[ $EUID -eq 0 ]] || die "run as root (sudo): it adds a network interface"
    [[ -x "$PY" ]] || die "no interpreter $PY (install.sh makes it; or pass --python)"
    "$PY" -c 'import pytest' 2>/dev/null || die "$PY has no pytest: $PY -m pip install pytest"
    "$PY" -c 'import companion._rnn' 2>/dev/null || die "$PY cannot import companion._rnn"
fi

say "== the vcan kernel module and $IFACE"
run modprobe vcan
CREATED=0
if [[ -e "/sys/class/net/$IFACE" ]]; then
    say "$IFACE exists already: used as it is"
else
    run ip link add dev "$IFACE" type vcan
    CREATED=1
fi
run ip link set "$IFACE" up

# shellcheck disable=SC2317  # called by the EXIT trap, which shellcheck does not follow
cleanup() {
    if [[ $CREATED -eq 1 && $KEEP -eq 0 ]]; then
        say "== removing $IFACE"
        run ip link del dev "$IFACE"
    fi
}
trap cleanup EXIT

say "== the needs_vcan tests (the installed companion, not the checkout's sources)"
# From / so that the checkout's own companion/ (no compiled module) is not the one imported.
TESTS=(
    "$PY" -m pytest -q -rs -p no:cacheprovider -c "$SRC/pyproject.toml" --rootdir "$SRC"
    -m needs_vcan "$SRC/tests/test_c_transport_socketcan.py"
)
say "+ (cd / && ${TESTS[*]})"
RC=0
if [[ $DRY_RUN -eq 0 ]]; then
    OUT="$(cd / && "${TESTS[@]}" 2>&1)" || RC=$?
    say "$OUT"
    if [[ $RC -eq 0 ]] && grep -q "skipped" <<<"$OUT"; then
        say "check-vcan.sh: a needs_vcan test skipped: that is a failure here"
        RC=1
    fi
fi

say "== the receive buffer: frames the kernel holds for an unread socket"
MEASURE='
import select, socket, struct
import numpy as np
from companion import _rnn
from companion.io.dronecan.c_transport import open_socketcan
from companion.io.dronecan.frame_array import FRAME_DTYPE
rx = open_socketcan("'"$IFACE"'")
tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
tx.bind(("'"$IFACE"'",))
sent = 0
for k in range(20000):
    try:
        tx.send(struct.pack("=IB3x8s", 0x80000000 | k, 8, bytes(8)))
        sent += 1
    except OSError:
        select.select([], [tx], [], 0.1)
out, drops, held = np.zeros(64, FRAME_DTYPE), np.zeros(1, np.uint32), 0
while (n := _rnn.socketcan_read(rx.fileno(), out, drops)) > 0:
    held += n
print(f"SO_RCVBUF {rx.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)} bytes charged; "
      f"{sent} frames sent unread, {held} held (about "
      f"{rx.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // max(held, 1)} bytes each); "
      "raise net.core.rmem_max for more")
'
say "+ $PY -c <measure the receive buffer>"
if [[ $DRY_RUN -eq 0 ]]; then
    (cd / && "$PY" -c "$MEASURE") || say "check-vcan.sh: the measurement failed (see above)"
fi

if [[ $DRY_RUN -eq 1 ]]; then
    say "check-vcan.sh: dry run: nothing was checked"
elif [[ $RC -eq 0 ]]; then
    say "check-vcan.sh: SocketCAN on this machine: ok"
else
    say "check-vcan.sh: SocketCAN on this machine: FAILED (status $RC)"
    RC=1
fi
exit "$RC"
