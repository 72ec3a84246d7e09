#!/usr/bin/env bash
# One command from a fresh clone: a virtual environment in .venv, the package with its C
# kernels built by the system compiler, then the main job on built-in defaults.
# Until the onboard app exists the main job is `companion bench` on the shipped fixture model.
# Extra arguments go to `companion bench` (try: bash scripts/quickstart.sh --quick).
set -euo pipefail
cd "$(dirname "$0")/.."

die() { echo "quickstart: $*" >&2; exit 1; }

command -v python3 >/dev/null || die "python3 not found (Debian/Raspberry Pi OS: apt install python3 python3-venv python3-dev)"
python3 - <<'PY' || die "Python 3.11 or newer is needed"
import sys
sys.exit(0 if sys.version_info >= (3, 11) else 1)
PY
command -v cc >/dev/null || command -v gcc >/dev/null || die "no C compiler (apt install build-essential)"

if [ ! -x .venv/bin/python ]; then
  echo "quickstart: creating .venv"
  python3 -m venv .venv || die "could not create .venv (apt install python3-venv)"
fi
echo "quickstart: installing companion and its benchmark extra into .venv (builds companion._rnn)"
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet ".[bench]"
echo "quickstart: running companion bench $*"
exec .venv/bin/companion bench "$@"
