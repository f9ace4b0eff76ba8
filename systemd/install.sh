#!/usr/bin/env bash
# Install relpose as a systemd service: a venv under /opt/relpose, the unit, the fleet
# configuration with the calibration files it references, and the udev rules; then enable
# (and optionally start) the service.
#   sudo systemd/install.sh [--config FILE] [--prefix /opt/relpose] [--no-start]
#   systemd/install.sh --config-only --config FILE --etc DIR [--prefix P]
#   sudo systemd/install.sh --uninstall [--prefix /opt/relpose]
# --config-only copies and checks the configuration (and its calibration files) into --etc
# (default /etc/relpose) with an existing $prefix/venv, and installs nothing else.
# An installed file (configuration, calibration, unit) that differs from the new one is kept
# beside it as FILE.bak-YYYYmmdd-HHMMSS before it is replaced. PYTHON=python3.11 picks the
# interpreter of the venv (default python3). --uninstall stops, disables and removes the unit
# and $prefix/venv and $prefix/docs; it keeps /etc/relpose, the recordings in /var/lib/relpose,
# the udev rules and any drop-in in relpose.service.d.
# INSTALL_ROOT (for the tests) puts /etc/relpose, the unit and the udev rules under a folder.
set -euo pipefail
umask 022  # a root umask of 027 or 077 would hide the venv and the config from the service

src=$(cd "$(dirname "$0")/.." && pwd)
prefix=/opt/relpose
root=${INSTALL_ROOT:-}
etc=$root/etc/relpose
config=""
start=1
config_only=0
uninstall=0
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=$2; shift 2 ;;
    --config) config=$2; shift 2 ;;
    --etc) etc=$2; shift 2 ;;
    --no-start) start=0; shift ;;
    --config-only) config_only=1; shift ;;
    --uninstall) uninstall=1; shift ;;
    *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
# the prefix goes into the unit's ExecStart= (systemd expands % and $) and a sed expression
[[ $prefix =~ ^/[A-Za-z0-9._/+-]+$ ]] || {
  echo "install.sh: --prefix '$prefix': an absolute path of letters, digits and ._/+- only" >&2
  exit 2
}
[ "$config_only" -eq 1 ] || [ "$(id -u)" -eq 0 ] \
  || { echo "install.sh: run as root (sudo)" >&2; exit 1; }
[ "$config_only" -eq 1 ] || [ "$etc" = "$root/etc/relpose" ] \
  || { echo "install.sh: --etc needs --config-only (the unit reads /etc/relpose)" >&2; exit 2; }

unit=$root/etc/systemd/system/relpose.service
rules=$root/etc/udev/rules.d/70-relpose.rules
stamp=$(date +%Y%m%d-%H%M%S)

# keep DST as DST.bak-STAMP if it exists and differs from SRC (an edit made in place there is
# not lost to a rerun of the install); return 1 if DST already has SRC's content
backup() {
  [ -e "$2" ] || return 0
  cmp -s "$1" "$2" && return 1
  cp -p "$2" "$2.bak-$stamp"
  echo "install.sh: $2 differs from the new one; the old one is kept as $2.bak-$stamp" >&2
}

# put SRC DST: install a config file (0644), creating folders; rerunning the install with the
# installed file itself as --config is not an error (GNU install refuses "the same file")
put() {
  [ "$1" -ef "$2" ] && return 0
  backup "$1" "$2" || return 0
  install -D -m 0644 "$1" "$2"
}

# Copy FILE and the calibration files it references into $etc (as relpose.yaml). A relative
# reference (resolved against FILE's folder) is copied to the same relative place under $etc,
# so the installed config reads it unchanged. An absolute reference outside $etc or one
# leaving FILE's folder (..) is refused with what to copy where: the service (DynamicUser,
# ProtectHome=yes) reads its configuration from $etc.
install_config() {
  local file=$1 dir refs id ref bad=0
  "$prefix/venv/bin/relpose" config check "$file" >/dev/null \
    || { echo "install.sh: $file: fix the configuration first" >&2; exit 1; }
  dir=$(cd "$(dirname "$file")" && pwd)
  refs=$("$prefix/venv/bin/python" - "$file" <<'PY'
import sys

import yaml

with open(sys.argv[1], encoding="utf-8") as fh:
    tree = yaml.safe_load(fh) or {}
for robot in tree.get("robots") or []:
    if isinstance(robot, dict) and robot.get("calibration") is not None:
        print(f"{robot.get('id')}\t{robot['calibration']}")
PY
  )
  while IFS=$'\t' read -r id ref; do
    [ -n "$ref" ] || continue
    case "$ref" in
      "$etc"/*) ;;
      /*)
        echo "install.sh: robot '$id': calibration $ref is outside $etc; copy it to" \
          "$etc/cal/$(basename "$ref") and reference it as cal/$(basename "$ref")" >&2
        bad=1 ;;
      ..|../*|*/../*|*/..)
        echo "install.sh: robot '$id': calibration $ref leaves the folder of $file; copy it" \
          "to $etc/cal/$(basename "$ref") and reference it as cal/$(basename "$ref")" >&2
        bad=1 ;;
    esac
  done <<< "$refs"
  [ "$bad" -eq 0 ] || exit 1
  install -d -m 0755 "$etc"
  put "$file" "$etc/relpose.yaml"
  while IFS=$'\t' read -r id ref; do
    case "$ref" in
      ""|/*) ;;
      *)
        put "$dir/$ref" "$etc/$ref"
        echo "robot $id: calibration $dir/$ref -> $etc/$ref" ;;
    esac
  done <<< "$refs"
  "$prefix/venv/bin/relpose" config check "$etc/relpose.yaml"
}

if [ "$uninstall" -eq 1 ]; then
  # only a prefix that holds a venv is ours to empty: a --prefix given by mistake (/usr, a
  # checkout) keeps its venv/ and docs/, and nothing is touched before that is known
  [ ! -e "$prefix/venv" ] || [ -f "$prefix/venv/pyvenv.cfg" ] \
    || { echo "install.sh: $prefix/venv is not a venv; left alone" >&2; exit 1; }
  systemctl disable --now relpose.service || true
  if [ -e "$unit" ]; then
    rm -f "$unit"
    echo "removed $unit"
  fi
  systemctl daemon-reload || true
  systemctl reset-failed relpose.service 2>/dev/null || true
  if [ -f "$prefix/venv/pyvenv.cfg" ]; then
    rm -rf "$prefix/venv" "$prefix/docs"
    echo "removed $prefix/venv and $prefix/docs"
    rmdir "$prefix" 2>/dev/null || true
  fi
  echo "kept $etc (configuration), /var/lib/relpose (outputs and recordings; the files are in" \
    "/var/lib/private/relpose), $rules and $unit.d/ if present: remove them by hand if unwanted"
  exit 0
fi

if [ "$config_only" -eq 1 ]; then
  [ -n "$config" ] || { echo "install.sh: --config-only needs --config FILE" >&2; exit 2; }
  install_config "$config"
  exit 0
fi

python=${PYTHON:-python3}
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || { echo "install.sh: needs Python >= 3.11 ($python); name one:" \
    "sudo PYTHON=python3.11 systemd/install.sh ..." >&2; exit 1; }
# Debian and Ubuntu ship venv's pip bootstrap (ensurepip) in a package of its own
"$python" -c 'import ensurepip, venv' 2>/dev/null || {
  version=$("$python" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
  echo "install.sh: $python cannot create a venv with pip; on Debian or Ubuntu:" \
    "apt-get install python$version-venv" >&2
  exit 1
}

echo "== venv in $prefix/venv"
mkdir -p "$prefix"
"$python" -m venv "$prefix/venv"
# Built from a copy: pip run as root in the checkout would leave root-owned build/ and
# *.egg-info there, and a stale build/lib would ship modules deleted since
build=$(mktemp -d)
trap 'rm -rf "$build"' EXIT
tar -C "$src" --exclude=.git --exclude=.venv --exclude=build --exclude='*.egg-info' \
  --exclude=__pycache__ -cf - . | tar -C "$build" -xf -
# the releases the test suite passed with (constraints.txt), not whatever is newest today
"$prefix/venv/bin/pip" install --quiet -c "$src/constraints.txt" --upgrade pip
"$prefix/venv/bin/pip" install --quiet -c "$src/constraints.txt" "$build"
mkdir -p "$prefix/docs" && cp "$src"/docs/*.md "$prefix/docs/"

echo "== configuration in $etc"
if [ -n "$config" ]; then
  install_config "$config"
elif [ -e "$etc/relpose.yaml" ]; then
  "$prefix/venv/bin/relpose" config check "$etc/relpose.yaml"
else
  echo "install.sh: no --config given and $etc/relpose.yaml missing" >&2
  echo "  write one (docs/config.md) and rerun, or pass --config FILE" >&2
  exit 1
fi

echo "== unit and udev rules"
sed "s#/opt/relpose#$prefix#g" "$src/systemd/relpose.service" > "$build/relpose.service"
if backup "$build/relpose.service" "$unit"; then
  [ ! -e "$unit.bak-$stamp" ] || echo "install.sh: put local settings of the unit in a" \
    "drop-in (sudo systemctl edit relpose), which the install leaves alone" >&2
  install -D -m 0644 "$build/relpose.service" "$unit"
fi
[ -e "$rules" ] || install -D -m 0644 "$src/systemd/70-relpose.rules" "$rules"
if grep -q '^SUBSYSTEM=="tty", KERNELS=="1-1.3"' "$rules"; then
  echo "install.sh: warning: $rules still has the example rule for USB port 1-1.3 live" \
    "(an earlier template): edit or comment it out" >&2
fi
systemd-analyze verify "$unit"
udevadm control --reload-rules 2>/dev/null || true
udevadm trigger --subsystem-match=tty 2>/dev/null || true  # the symlinks without a replug
systemctl daemon-reload
systemctl enable relpose.service
if [ "$start" -eq 1 ]; then
  # Type=notify: the restart waits for READY=1, which needs data from the devices; without
  # them it fails after TimeoutStartSec (systemd retries), no reason to stop the install
  systemctl restart relpose.service || echo "install.sh: warning: service not ready yet:" \
    "are the devices connected? see journalctl -u relpose" >&2
  systemctl --no-pager status relpose.service || true
fi
echo "installed; logs: journalctl -u relpose -f"
