#!/usr/bin/env bash
# One command from a fresh clone: a virtual environment in .venv, the package with its C
# kernels built by the system compiler, then the main job on built-in defaults: the SITL demo
# (`companion demo`: a simulated X500 loses a propeller, the onboard service finds it and
# releases the parachute through a mock PX4; docs/demo.md). It runs headless when there is no
# terminal and keeps its recording and timeline in ./companion-demo/.
# Extra arguments go to `companion demo` (try: bash scripts/quickstart.sh --fault motor_stop).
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
echo "quickstart: installing companion and its ground-station extra into .venv (builds companion._rnn)"
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet ".[monitor]"
record=companion-demo
mode=()
if [ ! -t 1 ]; then
  mode=(--headless)
  echo "quickstart: no terminal: running the demo headless (the timeline at the end)"
fi
echo "quickstart: running companion demo --record $record ${mode[*]} $*"
.venv/bin/companion demo --record "$record" "${mode[@]}" "$@"
echo "quickstart: the service's recording (CSV, input log) and the timeline: $record/ ($record/timeline.json)"
echo "quickstart: replay it with: .venv/bin/companion replay $record"
