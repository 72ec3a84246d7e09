#!/usr/bin/env bash
# Runs the Python binding's tests (cext/module.c, cext/engine_module.c and the kernels and the
# engine behind companion._rnn; the live path's decoder, transports and intake, whose thread
# decides with the engine) under ASan + UBSan. scripts/c_tests.sh covers the kernels and
# the engine alone; this covers the module: argument parsing, buffers handed over from NumPy,
# reference counts on the error paths.
#
# The package is built with COMPANION_SANITIZE=1 into DIR/lib (never over the developer's
# in-place module) and run from a scratch interpreter whose site-packages points at PYTHON's
# dependencies, so that no editable install shadows the sanitized build. libasan is preloaded
# into the interpreter; leak detection is off (CPython itself does not free everything at
# exit; the C tests keep leaks as errors). Any ASan or UBSan report aborts the run.
#
# Usage: scripts/sanitize_binding.sh [--build-dir DIR] [PYTEST_ARGS...]
#   PYTEST_ARGS default to the tests that drive companion._rnn. DIR defaults to build/asan.
# Environment: PYTHON (python3; its environment must hold numpy, pytest and hypothesis),
#   CC (gcc; its libasan is preloaded).
# Exit status: pytest's; 1 if a sanitizer reported (the report is printed), the build failed or
#   the module loaded is not the sanitized one.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PYTHON=${PYTHON:-python3}
CC=${CC:-gcc}
build_dir="$ROOT/build/asan"
if [ $# -ge 1 ] && [ "$1" = "--build-dir" ]; then
    [ $# -ge 2 ] || { echo "--build-dir needs a directory" >&2; exit 2; }
    build_dir=$2
    shift 2
fi
if [ $# -ge 1 ] && { [ "$1" = "-h" ] || [ "$1" = "--help" ]; }; then
    sed -n '2,17p' "${BASH_SOURCE[0]}"
    exit 0
fi
tests=("$@")
if [ ${#tests[@]} = 0 ]; then
    tests=("$ROOT/tests/test_predictor_input.py" "$ROOT/tests/test_predictor_parity.py"
           "$ROOT/tests/test_stream_anchor.py" "$ROOT/tests/test_stream_closed_loop.py"
           "$ROOT/tests/test_model_format.py" "$ROOT/tests/test_engine_binding.py"
           "$ROOT/tests/test_engine_parity.py::test_edge_inputs_decide_alike"
           "$ROOT/tests/test_engine_parity.py::test_live_streams_decide_alike"
           "$ROOT/tests/test_engine_parity.py::test_run_refuses_a_bad_record_and_takes_nothing"
           "$ROOT/tests/test_c_dronecan.py" "$ROOT/tests/test_c_transport.py"
           "$ROOT/tests/test_live_intake.py")
fi

libasan=$("$CC" -print-file-name=libasan.so)
if [ ! -e "$libasan" ]; then
    echo "sanitize_binding: $CC has no libasan.so; install it with: apt-get install gcc" >&2
    exit 127
fi

echo "== building companion with COMPANION_SANITIZE=1 into $build_dir/lib"
rm -rf "${build_dir:?}/lib" "${build_dir:?}/tmp"
t0=$SECONDS
(cd "$ROOT" && CC=$CC COMPANION_SANITIZE=1 COMPANION_WERROR=1 "$PYTHON" setup.py -q build \
    --build-base "$build_dir/tmp" --build-lib "$build_dir/lib" >/dev/null)
echo "== built in $((SECONDS - t0)) s"

# A scratch interpreter: PYTHON's packages through a .pth, without its .pth files (an editable
# install of companion would otherwise win over the build above).
venv="$build_dir/venv"
if [ ! -x "$venv/bin/python" ]; then
    "$PYTHON" -m venv --without-pip "$venv"
fi
deps=$("$PYTHON" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "$deps" >"$site/companion_deps.pth"

export LD_PRELOAD=$libasan
# Reports go to files: pytest captures stderr, and a halted process takes the capture with it.
logs="$build_dir/sanitizer-logs"
rm -rf "$logs"
mkdir -p "$logs"
export ASAN_OPTIONS=detect_leaks=0:halt_on_error=1:abort_on_error=0:log_path=$logs/asan
export UBSAN_OPTIONS=halt_on_error=1:print_stacktrace=1:log_path=$logs/ubsan
export PYTHONPATH=$build_dir/lib
# -P: the working directory (the repository, with its unsanitized module) is not on sys.path
"$venv/bin/python" -P - <<'PY'
import companion._rnn as rnn
flags = rnn.build_info()["flags"]
where = rnn.__file__
print(f"== companion._rnn from {where}\n   flags {flags}")
if "-fsanitize=address" not in flags:
    raise SystemExit("sanitize_binding: the module loaded is not the sanitized build")
PY

echo "== pytest under ASan + UBSan: ${tests[*]}"
rc=0
"$venv/bin/python" -P -m pytest -q -p no:cacheprovider --rootdir "$ROOT" \
    -c "$ROOT/pyproject.toml" "${tests[@]}" || rc=$?
shopt -s nullglob
reports=("$logs"/*)
if [ ${#reports[@]} != 0 ]; then
    for report in "${reports[@]}"; do echo "== $report"; cat "$report"; done
    echo "sanitize_binding: the sanitizers reported an error (above)" >&2
    exit 1
fi
exit $rc
