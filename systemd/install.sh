#!/usr/bin/env bash
# Install the daemon on the onboard computer as a systemd service.
#   sudo systemd/install.sh            (from a checkout of this repository)
# Creates /opt/companion with its own virtual environment, a 'companion' user, the config at
# /etc/companion/config.yaml (kept if present), and enables companion.service.
set -euo pipefail
[ "$(id -u)" -eq 0 ] || { echo "run as root (sudo $0)" >&2; exit 1; }
src="$(cd "$(dirname "$0")/.." && pwd)"
id companion >/dev/null 2>&1 || useradd --system --home /var/lib/companion --shell /usr/sbin/nologin companion
mkdir -p /opt/companion /etc/companion
cp -r "$src/companion" "$src/mission" "$src/sitl" "$src/pyproject.toml" "$src/README.md" /opt/companion/
python3 -m venv /opt/companion/.venv
/opt/companion/.venv/bin/pip install --quiet /opt/companion
if [ ! -f /etc/companion/config.yaml ]; then
  cp "$src/systemd/config.example.yaml" /etc/companion/config.yaml
  echo "wrote /etc/companion/config.yaml: edit the MAVLink connection and camera before starting"
fi
install -m 0644 "$src/systemd/companion.service" /etc/systemd/system/companion.service
systemctl daemon-reload
systemctl enable companion.service
echo "installed; start with: systemctl start companion; logs: journalctl -u companion -f"
