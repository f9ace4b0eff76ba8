#!/usr/bin/env bash
# Install relpose as a systemd service: a venv under /opt/relpose, the unit, an example
# configuration and the udev rules; then enable (and optionally start) the service.
#   sudo systemd/install.sh [--config FILE] [--prefix /opt/relpose] [--no-start]
set -euo pipefail

src=$(cd "$(dirname "$0")/.." && pwd)
prefix=/opt/relpose
config=""
start=1
while [ $# -gt 0 ]; do
  case "$1" in
    --prefix) prefix=$2; shift 2 ;;
    --config) config=$2; shift 2 ;;
    --no-start) start=0; shift ;;
    *) echo "install.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root (sudo)" >&2; exit 1; }

python=${PYTHON:-python3}
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
  || { echo "install.sh: needs Python >= 3.11 ($python)" >&2; exit 1; }

echo "== venv in $prefix/venv"
mkdir -p "$prefix"
"$python" -m venv "$prefix/venv"
"$prefix/venv/bin/pip" install --quiet --upgrade pip
"$prefix/venv/bin/pip" install --quiet "$src"
mkdir -p "$prefix/docs" && cp "$src"/docs/*.md "$prefix/docs/"

echo "== configuration in /etc/relpose"
install -d -m 0755 /etc/relpose
if [ -n "$config" ]; then
  install -m 0644 "$config" /etc/relpose/relpose.yaml
elif [ ! -e /etc/relpose/relpose.yaml ]; then
  echo "install.sh: no --config given and /etc/relpose/relpose.yaml missing" >&2
  echo "  write one (docs/config.md) and rerun, or pass --config FILE" >&2
  exit 1
fi
"$prefix/venv/bin/relpose" config check /etc/relpose/relpose.yaml

echo "== unit and udev rules"
unit=/etc/systemd/system/relpose.service
sed "s#/opt/relpose#$prefix#g" "$src/systemd/relpose.service" > "$unit"
[ -e /etc/udev/rules.d/70-relpose.rules ] \
  || install -m 0644 "$src/systemd/70-relpose.rules" /etc/udev/rules.d/70-relpose.rules
systemd-analyze verify "$unit"
udevadm control --reload-rules 2>/dev/null || true
systemctl daemon-reload
systemctl enable relpose.service
if [ "$start" -eq 1 ]; then
  systemctl restart relpose.service
  systemctl --no-pager status relpose.service || true
fi
echo "installed; logs: journalctl -u relpose -f"
