#!/usr/bin/env bash
# Installs companion on a Raspberry Pi running Raspberry Pi OS 64-bit (Debian bookworm, arm64):
# system packages, an unprivileged `companion` user, a venv in /opt/companion with the C
# kernels built for this CPU, mavlink-router, and the unit and configuration files from
# deploy/ and params/. docs/operator.md walks through it; run from a checkout, as root:
#
#   sudo deploy/install.sh [--vehicle x500_v1] [--gcs 192.168.1.20]
#
# Options:
#   --dry-run        print every action, change nothing
#   --root DIR       install the files under DIR instead of /, and only print what would
#                    change the running system (apt, useradd, pip, systemctl): for tests and
#                    for building an image
#   --vehicle NAME   params/NAME.toml becomes /etc/companion/NAME.toml (default x500_v1)
#   --gcs ADDRESS    the ground station's address for mavlink-router (default: none yet)
#
# Idempotent: files already as wanted are left alone (their dates too), packages and the user
# are only added when missing. Configuration the operator edits (/etc/companion/NAME.toml,
# /etc/mavlink-router/main.conf) is installed once and never overwritten; files companion owns
# (the unit, networkd, mosquitto's conf.d and ACLs, PX4 parameter files) are replaced when the
# checkout has a different version.
set -euo pipefail

SRC="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ROOT=""
DRY_RUN=0
VEHICLE="x500_v1"
GCS=""
# mavlink-router is not packaged for Debian: built from this tag when mavlink-routerd is absent.
MAVLINK_ROUTER_TAG="v4"
PREFIX="/opt/companion"

usage() { sed -n '2,/^set -euo/{/^set -euo/d;s/^# \{0,1\}//;p}' "${BASH_SOURCE[0]}"; }

die() {
    printf 'install.sh: error: %s\n' "$*" >&2
    exit 2
}

while [[ $# -gt 0 ]]; do
    case "$1" in
    --dry-run) DRY_RUN=1 ;;
    --root)
        [[ $# -ge 2 ]] || die "--root needs a directory"
        ROOT="$2"
        shift
        ;;
    --vehicle)
        [[ $# -ge 2 ]] || die "--vehicle needs a name"
        VEHICLE="$2"
        shift
        ;;
    --gcs)
        [[ $# -ge 2 ]] || die "--gcs needs an address"
        GCS="$2"
        shift
        ;;
    -h | --help)
        usage
        exit 0
        ;;
    *) die "unknown option $1 (try --help)" ;;
    esac
    shift
done

[[ "$VEHICLE" =~ ^[A-Za-z0-9_-]+$ ]] || die "--vehicle $VEHICLE: letters, digits, _ and - only"
PARAMS_SRC="$SRC/params/$VEHICLE.toml"
[[ -f "$PARAMS_SRC" ]] || die "no parameters file $PARAMS_SRC for vehicle $VEHICLE"
# An address mavlink-routerd can parse: IPv4, or IPv6 in brackets. Anything else would stop
# the router, and companion's MAVLink link with it.
if [[ -n "$GCS" ]] && ! [[ "$GCS" =~ ^[0-9]{1,3}(\.[0-9]{1,3}){3}$ || "$GCS" =~ ^\[[0-9A-Fa-f:]+\]$ ]]; then
    die "--gcs $GCS: an IPv4 address, or an IPv6 address in brackets"
fi
if [[ -n "$ROOT" ]]; then
    [[ -d "$ROOT" ]] || die "--root $ROOT is not a directory"
    ROOT="$(cd "$ROOT" && pwd)"
    [[ "$ROOT" != "/" ]] || die "--root / is the real system: leave --root out instead"
elif [[ $DRY_RUN -eq 0 && $EUID -ne 0 ]]; then
    die "run as root (sudo), or with --dry-run or --root DIR"
fi

CHANGED=0
UNCHANGED=0

say() { printf '%s\n' "$*"; }

# A command that changes the running system: run it, or only print it with --dry-run and
# with --root (a temporary root has no apt, users or systemd of its own).
system() {
    local shown
    shown="$(printf '%q ' "$@")"
    if [[ $DRY_RUN -eq 1 || -n "$ROOT" ]]; then
        say "would run: ${shown% }"
    else
        say "run: ${shown% }"
        "$@"
    fi
}

# A directory under the root (a dry run remembers what it would have made, to say it once).
declare -A WOULD_MAKE=()
make_dir() { # mode path
    local dest="$ROOT$2"
    if [[ -d "$dest" || -n "${WOULD_MAKE[$2]:-}" ]]; then
        return 0
    fi
    if [[ $DRY_RUN -eq 1 ]]; then
        WOULD_MAKE[$2]=1
        say "would create directory $2 (mode $1)"
    else
        install -d -m "$1" "$dest"
        say "created directory $2"
    fi
}

# Install one file under the root. Mode "replace": written when absent or different. Mode
# "keep": written only when absent (the operator's configuration).
put_file() { # replace|keep mode source-file destination [what the source is, for messages]
    local policy="$1" mode="$2" from="$3" dest="$ROOT$4" label="${5:-${3#"$SRC"/}}"
    make_dir 0755 "$(dirname "$4")"
    if [[ -f "$dest" ]] && cmp -s "$from" "$dest"; then
        UNCHANGED=$((UNCHANGED + 1))
        say "unchanged $4"
        return 0
    fi
    if [[ -f "$dest" && "$policy" == keep ]]; then
        UNCHANGED=$((UNCHANGED + 1))
        say "kept $4 (yours: it differs from $label, compare them)"
        return 0
    fi
    CHANGED=$((CHANGED + 1))
    if [[ $DRY_RUN -eq 1 ]]; then
        say "would install $4 (mode $mode) from $label"
    else
        install -m "$mode" "$from" "$dest"
        say "installed $4"
    fi
}

# A file whose text is made here (a placeholder filled in): staged in a temporary file, then
# installed by put_file like the others.
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

MODE_NOTE=""
if [[ $DRY_RUN -eq 1 ]]; then MODE_NOTE=" (dry run: nothing is changed)"; fi
say "companion install from $SRC${ROOT:+ into $ROOT}$MODE_NOTE"

say ""
say "== system packages"
# python3-venv/-dev and a compiler for the C kernels; can-utils (candump) for troubleshooting;
# mosquitto for the ground station; git, meson and ninja to build mavlink-router.
PACKAGES=(python3-venv python3-dev gcc make can-utils mosquitto mosquitto-clients openssl
    git meson ninja-build pkg-config g++)
missing=()
for p in "${PACKAGES[@]}"; do
    if [[ -n "$ROOT" ]] || ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'ok installed'; then
        missing+=("$p")
    fi
done
if [[ ${#missing[@]} -gt 0 ]]; then
    system apt-get update
    system apt-get install -y --no-install-recommends "${missing[@]}"
else
    say "all installed: ${PACKAGES[*]}"
fi

say ""
say "== the companion user"
# A system user without a login or home. It needs no group for CAN: opening a raw CAN socket
# (PF_CAN, CAN_RAW) and binding it to can0 takes no capability in Linux, and bringing can0
# up at 1 Mbit/s is systemd-networkd's job. It is not in dialout either: the UART to PX4
# belongs to mavlink-router (root). systemd creates /var/lib/companion (StateDirectory=).
if [[ -z "$ROOT" ]] && id companion >/dev/null 2>&1; then
    say "user companion exists"
else
    system useradd --system --user-group --no-create-home --home-dir /var/lib/companion \
        --shell /usr/sbin/nologin --comment "companion onboard service" companion
fi

say ""
say "== the venv in $PREFIX/venv, the C kernels built for this CPU"
# COMPANION_NATIVE=1 makes setup.py add -mcpu=native on aarch64 (the Pi's Cortex-A72/A76
# tuning on top of the NEON the portable build has); pip builds a wheel from the checkout.
make_dir 0755 "$PREFIX"
system python3 -m venv "$PREFIX/venv"
system "$PREFIX/venv/bin/python" -m pip install --quiet --upgrade pip
system env COMPANION_NATIVE=1 "$PREFIX/venv/bin/python" -m pip install --quiet "$SRC"

say ""
say "== mavlink-router $MAVLINK_ROUTER_TAG"
if [[ -z "$ROOT" ]] && command -v mavlink-routerd >/dev/null 2>&1; then
    say "mavlink-routerd found: $(command -v mavlink-routerd)"
else
    MR=/usr/local/src/mavlink-router
    if [[ -n "$ROOT" || ! -d "$MR/.git" ]]; then
        system git clone --depth 1 --branch "$MAVLINK_ROUTER_TAG" --recurse-submodules \
            --shallow-submodules https://github.com/mavlink-router/mavlink-router.git "$MR"
    fi
    if [[ -n "$ROOT" || ! -d "$MR/build" ]]; then
        system meson setup --buildtype=release "$MR/build" "$MR"
    fi
    # Installs /usr/local/bin/mavlink-routerd and mavlink-router.service (reads main.conf).
    system ninja -C "$MR/build" install
fi

say ""
say "== files"
put_file replace 0644 "$SRC/deploy/systemd/companion.service" /etc/systemd/system/companion.service
if [[ "$VEHICLE" != x500_v1 ]]; then
    printf '# Written by deploy/install.sh --vehicle %s\n[Service]\nEnvironment=COMPANION_PARAMS=/etc/companion/%s.toml\n' \
        "$VEHICLE" "$VEHICLE" >"$TMP/vehicle.conf"
    put_file replace 0644 "$TMP/vehicle.conf" /etc/systemd/system/companion.service.d/vehicle.conf \
        "a drop-in for --vehicle $VEHICLE"
fi
put_file replace 0644 "$SRC/deploy/network/80-can.network" /etc/systemd/network/80-can.network
put_file replace 0644 "$SRC/deploy/mosquitto/companion.conf" /etc/mosquitto/conf.d/companion.conf
put_file replace 0644 "$SRC/deploy/mosquitto/companion.acl" /etc/mosquitto/companion.acl
put_file replace 0644 "$SRC/deploy/mosquitto/companion-local.acl" /etc/mosquitto/companion-local.acl
sed "s/^Address=GCS_ADDRESS$/Address=${GCS:-127.0.0.1}/" "$SRC/deploy/mavlink-router/main.conf" >"$TMP/main.conf"
put_file keep 0644 "$TMP/main.conf" /etc/mavlink-router/main.conf \
    "deploy/mavlink-router/main.conf with the ground station at ${GCS:-127.0.0.1}"
put_file keep 0644 "$PARAMS_SRC" "/etc/companion/$VEHICLE.toml"
for f in "$SRC"/params/px4/*.params; do
    put_file replace 0644 "$f" "$PREFIX/share/px4/$(basename "$f")"
done
put_file replace 0644 "$SRC/docs/operator.md" "$PREFIX/share/doc/operator.md"

say ""
say "== services"
system systemctl daemon-reload
# networkd brings can0 up; it touches only links with a .network file, so NetworkManager keeps
# Wi-Fi and Ethernet. Its wait-online unit (enabled along with it) would wait for a link it is
# never told to bring online and delay every boot: disabled.
system systemctl enable --now systemd-networkd.service
system systemctl disable systemd-networkd-wait-online.service
system networkctl reload
# Enabled, not started: check the parameters first (below).
system systemctl enable mavlink-router.service mosquitto.service companion.service

say ""
say "== the parameters, as the service will read them"
if [[ $DRY_RUN -eq 1 || -n "$ROOT" ]]; then
    say "would run: $PREFIX/venv/bin/companion run --check --params /etc/companion/$VEHICLE.toml"
elif ! "$PREFIX/venv/bin/companion" run --check --params "/etc/companion/$VEHICLE.toml"; then
    say "warning: /etc/companion/$VEHICLE.toml is refused (above): fix it before starting companion"
fi

say ""
say "$CHANGED file(s) to change, $UNCHANGED already in place"
if [[ -z "$GCS" ]]; then
    say "warning: no --gcs: mavlink-router sends the ground station's copy to 127.0.0.1 (nobody)."
    say "         Set Address= under [UdpEndpoint gcs] in /etc/mavlink-router/main.conf."
fi
say "next (docs/operator.md): the CAN HAT overlay and the UART in config.txt, the TLS files and"
say "password file for mosquitto (commands in /etc/mosquitto/conf.d/companion.conf), the PX4"
say "parameters in $PREFIX/share/px4, then: companion run --check --params /etc/companion/$VEHICLE.toml"
say "and: systemctl start mavlink-router mosquitto companion"
