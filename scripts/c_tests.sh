#!/usr/bin/env bash
# Holds the C kernels (cext/, without the Python module) to the golden vectors of the NumPy
# reference, in the builds that matter:
#   native   gcc with ASan + UBSan, no recovery, leaks are errors (memory bugs hide in -O3)
#   clang    the same with clang: the kernels' vector code must build warning-free (-Werror)
#            and give the same answers with either compiler
#   aarch64  aarch64-linux-gnu-gcc -static, run under qemu-aarch64: the Raspberry Pi build,
#            so that an x86-only kernel can never ship
#
# Usage: scripts/c_tests.sh [--native] [--clang] [--aarch64] [--build-dir DIR] [GOLDEN_DIR]
#   No mode flag runs all three. Without GOLDEN_DIR the files are generated into the build dir
#   by tests/golden/make_golden.py. Build outputs go to DIR (default build/c_tests, gitignored).
# Environment: CC (gcc), CLANG (clang), CROSS_CC (aarch64-linux-gnu-gcc), QEMU (qemu-aarch64),
#   QEMU_CPU (cortex-a72, the Pi 4's core), PYTHON (python3).
# Exit status: 0 all passed, 1 a check or build failed, 2 usage, 127 a tool is missing.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CC=${CC:-gcc}
CLANG=${CLANG:-clang}
CROSS_CC=${CROSS_CC:-aarch64-linux-gnu-gcc}
QEMU=${QEMU:-qemu-aarch64}
QEMU_CPU=${QEMU_CPU:-cortex-a72}
PYTHON=${PYTHON:-python3}

run_native=0
run_clang=0
run_aarch64=0
build_dir="$ROOT/build/c_tests"
golden_dir=""
while [ $# -gt 0 ]; do
    case "$1" in
        --native) run_native=1 ;;
        --clang) run_clang=1 ;;
        --aarch64) run_aarch64=1 ;;
        --build-dir) [ $# -ge 2 ] || { echo "--build-dir needs a directory" >&2; exit 2; }
                     build_dir=$2; shift ;;
        -h|--help) sed -n '2,15p' "${BASH_SOURCE[0]}"; exit 0 ;;
        -*) echo "unknown option: $1" >&2; exit 2 ;;
        *) [ -z "$golden_dir" ] || { echo "one GOLDEN_DIR only" >&2; exit 2; }
           golden_dir=$1 ;;
    esac
    shift
done
if [ $run_native = 0 ] && [ $run_clang = 0 ] && [ $run_aarch64 = 0 ]; then
    run_native=1; run_clang=1; run_aarch64=1
fi

need() { # tool, how to install it
    if ! command -v "$1" >/dev/null 2>&1; then
        echo "c_tests: $1 not found; install it with: $2" >&2
        exit 127
    fi
}

mkdir -p "$build_dir"
if [ -z "$golden_dir" ]; then
    golden_dir="$build_dir/golden"
    echo "== generating golden files into $golden_dir"
    "$PYTHON" "$ROOT/tests/golden/make_golden.py" "$golden_dir" >/dev/null
fi
shopt -s nullglob
golden=("$golden_dir"/*.gold)
shopt -u nullglob
if [ ${#golden[@]} = 0 ]; then
    echo "c_tests: no .gold files in $golden_dir" >&2
    exit 1
fi

# The flags of setup.py plus -Werror; the library's C files only, never module.c (Python).
FLAGS=(-O3 -std=c99 -ffp-contract=fast -Wall -Wextra -Werror -Wno-psabi -I"$ROOT/cext")
SRC=("$ROOT/cext/cmp_model.c" "$ROOT/cext/cmp_kernels.c" "$ROOT/cext/cmp_thesis.c"
     "$ROOT/cext/cmp_stream.c" "$ROOT/cext/tests/golden_common.c"
     "$ROOT/cext/tests/golden_main.c")

# Run a test binary (the command in "$@"), show its output, and insist on "N passed, 0 failed".
run_checks() {
    local label=$1 log="$build_dir/$1.log"
    shift
    local t0=$SECONDS rc=0
    echo "== running ($label): $* <${#golden[@]} golden files>"
    "$@" "${golden[@]}" >"$log" 2>&1 || rc=$?
    cat "$log"
    local summary
    summary=$(grep -E '^[0-9]+ passed, [0-9]+ failed$' "$log" | tail -n 1 || true)
    echo "== $label: exit $rc, ${summary:-no summary line}, $((SECONDS - t0)) s"
    if [ $rc != 0 ] || ! [[ "$summary" =~ ^[1-9][0-9]*\ passed,\ 0\ failed$ ]]; then
        echo "c_tests: $label FAILED" >&2
        return 1
    fi
}

# Build with a host compiler under ASan + UBSan and run: label, compiler.
run_sanitized() {
    local label=$1 compiler=$2
    local exe="$build_dir/golden_$label"
    local cmd=("$compiler" "${FLAGS[@]}" -g -fno-omit-frame-pointer
               "-fsanitize=address,undefined" -fno-sanitize-recover=all "${SRC[@]}" -lm -o "$exe")
    echo "== building ($label, ASan + UBSan): ${cmd[*]}"
    local t0=$SECONDS
    "${cmd[@]}" || { echo "c_tests: $label build FAILED" >&2; return 1; }
    echo "== built in $((SECONDS - t0)) s"
    # detect_leaks: every buffer the program allocates must be freed
    ASAN_OPTIONS=detect_leaks=1:halt_on_error=1:abort_on_error=0 \
    UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
        run_checks "$label" "$exe"
}

status=0
if [ $run_native = 1 ]; then
    need "$CC" "apt-get install gcc"
    run_sanitized native_asan "$CC" || status=1
fi

if [ $run_clang = 1 ]; then
    need "$CLANG" "apt-get install clang"
    "$CLANG" --version | head -n 1
    run_sanitized clang_asan "$CLANG" || status=1
fi

if [ $run_aarch64 = 1 ]; then
    need "$CROSS_CC" "apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross"
    need "$QEMU" "apt-get install qemu-user"
    exe="$build_dir/golden_aarch64"
    cmd=("$CROSS_CC" "${FLAGS[@]}" -static "${SRC[@]}" -lm -o "$exe")
    echo "== building (aarch64, static): ${cmd[*]}"
    t0=$SECONDS
    qemu_cmd=("$QEMU" -cpu "$QEMU_CPU")
    if ! "${cmd[@]}"; then
        # no static libc for the target: link dynamically, qemu finds the loader in the sysroot
        cmd=("$CROSS_CC" "${FLAGS[@]}" "${SRC[@]}" -lm -o "$exe")
        echo "== static link failed; building dynamic: ${cmd[*]}"
        "${cmd[@]}"
        qemu_cmd+=(-L /usr/aarch64-linux-gnu)
    fi
    echo "== built in $((SECONDS - t0)) s"
    run_checks aarch64_qemu "${qemu_cmd[@]}" "$exe" || status=1
fi

if [ $status = 0 ]; then echo "c_tests: all passed"; fi
exit $status
