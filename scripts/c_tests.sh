#!/usr/bin/env bash
# Holds the C kernels and the detector engine (cext/, without the Python module) to golden
# vectors made in Python, in the builds that matter:
#   native   gcc with ASan + UBSan, no recovery, leaks are errors (memory bugs hide in -O3)
#   clang    the same with clang: the kernels' vector code must build warning-free (-Werror)
#            and give the same answers with either compiler
#   aarch64  aarch64-linux-gnu-gcc -static, run under qemu-aarch64: the Raspberry Pi build,
#            so that an x86-only kernel can never ship
# Two programs per build: cext/tests/golden_main.c (the kernels against the NumPy reference,
# FILE.gold) and cext/tests/engine_golden_main.c (the engine against the Python Pipeline,
# FILE.egold). Each prints "== LABEL: exit N, N passed, N failed, N s" (LABEL: native_asan,
# clang_asan, aarch64_qemu, each with _engine for the engine's program).
#
# Usage: scripts/c_tests.sh [--native] [--clang] [--aarch64] [--build-dir DIR] [GOLDEN_DIR]
#   No mode flag runs all three. GOLDEN_DIR must hold both kinds of file; without it they are
#   generated into the build dir by tests/golden/make_golden.py and make_engine_golden.py.
#   Build outputs go to DIR (default build/c_tests, gitignored).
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
        -h|--help) sed -n '2,22p' "${BASH_SOURCE[0]}"; exit 0 ;;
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
    t0=$SECONDS
    "$PYTHON" "$ROOT/tests/golden/make_golden.py" "$golden_dir" >/dev/null
    "$PYTHON" "$ROOT/tests/golden/make_engine_golden.py" "$golden_dir" >/dev/null
    echo "== generated in $((SECONDS - t0)) s"
fi
shopt -s nullglob
golden=("$golden_dir"/*.gold)
engine_golden=("$golden_dir"/*.egold)
shopt -u nullglob
if [ ${#golden[@]} = 0 ] || [ ${#engine_golden[@]} = 0 ]; then
    echo "c_tests: $golden_dir needs .gold and .egold files (${#golden[@]} and" \
         "${#engine_golden[@]} there)" >&2
    exit 1
fi

# The flags of setup.py plus -Werror; the library's C files only, never the modules (Python).
FLAGS=(-O3 -std=c99 -ffp-contract=fast -Wall -Wextra -Werror -Wno-psabi -I"$ROOT/cext")
SRC=("$ROOT/cext/cmp_model.c" "$ROOT/cext/cmp_kernels.c" "$ROOT/cext/cmp_thesis.c"
     "$ROOT/cext/cmp_stream.c" "$ROOT/cext/cmp_engine.c" "$ROOT/cext/tests/golden_common.c"
     "$ROOT/cext/tests/golden_main.c" "$ROOT/cext/tests/engine_golden_main.c")
# what each program links, of the objects of SRC
KERNELS_OBJ=(cmp_model cmp_kernels cmp_thesis cmp_stream golden_common golden_main)
ENGINE_OBJ=(cmp_model cmp_kernels cmp_thesis cmp_stream cmp_engine golden_common
            engine_golden_main)

# Run a test program (the command in "$@", its files last), show its output, and insist on
# "N passed, 0 failed".
run_checks() {
    local label=$1 log="$build_dir/$1.log"
    shift
    local t0=$SECONDS rc=0
    echo "== running ($label): $*"
    "$@" >"$log" 2>&1 || rc=$?
    cat "$log"
    local summary
    summary=$(grep -E '^[0-9]+ passed, [0-9]+ failed$' "$log" | tail -n 1 || true)
    echo "== $label: exit $rc, ${summary:-no summary line}, $((SECONDS - t0)) s"
    if [ $rc != 0 ] || ! [[ "$summary" =~ ^[1-9][0-9]*\ passed,\ 0\ failed$ ]]; then
        echo "c_tests: $label FAILED" >&2
        return 1
    fi
}

# Build both programs: label, then the compiler and its flags. SRC is compiled once, two files
# at a time, into $build_dir/LABEL/; the programs are $build_dir/LABEL/golden and .../engine.
build() {
    local label=$1
    shift
    local dir="$build_dir/$label" pids=() rc=0 src name
    mkdir -p "$dir"
    echo "== building ($label): $* -c SRC; then linked with -lm"
    local t0=$SECONDS
    for src in "${SRC[@]}"; do
        name=$(basename "$src" .c)
        "$@" -c "$src" -o "$dir/$name.o" &
        pids+=($!)
        if [ ${#pids[@]} = 2 ]; then
            wait "${pids[0]}" || rc=1
            pids=("${pids[1]}")
        fi
    done
    for pid in "${pids[@]}"; do wait "$pid" || rc=1; done
    [ $rc = 0 ] || { echo "c_tests: $label build FAILED" >&2; return 1; }
    local kernels=() engine=() o
    for o in "${KERNELS_OBJ[@]}"; do kernels+=("$dir/$o.o"); done
    for o in "${ENGINE_OBJ[@]}"; do engine+=("$dir/$o.o"); done
    if ! "$@" "${kernels[@]}" -lm -o "$dir/golden" || ! "$@" "${engine[@]}" -lm -o "$dir/engine"
    then
        echo "c_tests: $label link FAILED" >&2
        return 1
    fi
    echo "== built in $((SECONDS - t0)) s"
}

# Run both programs of a build: label, then the command that runs a program (empty: none).
run_both() {
    local label=$1 rc=0
    shift
    run_checks "$label" "$@" "$build_dir/$label/golden" "${golden[@]}" || rc=1
    run_checks "${label}_engine" "$@" "$build_dir/$label/engine" "${engine_golden[@]}" || rc=1
    return $rc
}

# Build both programs with a host compiler under ASan + UBSan and run them: label, compiler.
run_sanitized() {
    local label=$1 compiler=$2
    build "$label" "$compiler" "${FLAGS[@]}" -g -fno-omit-frame-pointer \
        "-fsanitize=address,undefined" -fno-sanitize-recover=all || return 1
    # detect_leaks: every buffer the programs allocate must be freed
    ASAN_OPTIONS=detect_leaks=1:halt_on_error=1:abort_on_error=0 \
    UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
        run_both "$label"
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
    qemu_cmd=("$QEMU" -cpu "$QEMU_CPU")
    if ! build aarch64_qemu "$CROSS_CC" "${FLAGS[@]}" -static; then
        # no static libc for the target: link dynamically, qemu finds the loader in the sysroot
        echo "== static build failed; building dynamic"
        qemu_cmd+=(-L /usr/aarch64-linux-gnu)
        build aarch64_qemu "$CROSS_CC" "${FLAGS[@]}" || exit 1
    fi
    run_both aarch64_qemu "${qemu_cmd[@]}" || status=1
fi

if [ $status = 0 ]; then echo "c_tests: all passed"; fi
exit $status
