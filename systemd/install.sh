#!/usr/bin/env bash
# Install the daemon on the onboard computer as a systemd service, from a checkout of this
# repository:
#   sudo systemd/install.sh                  install, or upgrade the code of an installed one
#   sudo systemd/install.sh --uninstall      remove the service, its code and its user; keep
#                                            /etc/companion (the config) and /var/lib/companion
#   sudo systemd/install.sh --uninstall --purge    remove those as well
# Options:
#   --root DIR               install into DIR as if it were / (an image being built, a check);
#                            DESTDIR=DIR in the environment does the same. systemctl is skipped.
#   --system-site-packages   let the service's environment see the system's Python packages
#                            (e.g. a JetPack image's OpenCV or onnxruntime-gpu)
# Creates /opt/companion/.venv with the package installed from this checkout (`pip install .`:
# the runtime dependencies only), a 'companion' system user, /etc/companion/config.yaml from
# systemd/config.vehicle.example.yaml when there is none (an existing one is never touched), and
# installs and enables companion.service. Running it again upgrades the code in place.
# PYTHON names the interpreter (default python3); pip's own PIP_* variables apply.
set -euo pipefail

usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; }

root="${DESTDIR:-}"
action=install
purge=0
venv_opts=()
while [ $# -gt 0 ]; do
  case "$1" in
    --root) [ $# -ge 2 ] || { echo "install.sh: --root needs a directory" >&2; exit 2; }; root="$2"; shift 2 ;;
    --root=*) root="${1#--root=}"; shift ;;
    --uninstall) action=uninstall; shift ;;
    --purge) purge=1; shift ;;
    --system-site-packages) venv_opts+=(--system-site-packages); shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "install.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
if [ "$purge" = 1 ] && [ "$action" != uninstall ]; then
  echo "install.sh: --purge goes with --uninstall" >&2; exit 2
fi
if [ -n "$root" ]; then
  mkdir -p "$root"
  root="$(cd "$root" && pwd)"
  [ "$root" = / ] && root=""
fi
[ "$(id -u)" -eq 0 ] || { echo "install.sh: run as root (sudo $0)" >&2; exit 1; }

src="$(cd "$(dirname "$0")/.." && pwd)"
python="${PYTHON:-python3}"
opt="$root/opt/companion"
etc="$root/etc/companion"
unit="$root/etc/systemd/system/companion.service"

# systemctl only for the running system's own root, and only where systemd runs
systemd_here() {
  if [ -n "$root" ]; then
    echo "install.sh: installing into $root: systemctl skipped"
    return 1
  fi
  if [ ! -d /run/systemd/system ]; then
    echo "install.sh: systemd is not running on this machine: systemctl skipped"
    return 1
  fi
  return 0
}

user_tool() {  # useradd/userdel, on the target root's user database
  if [ -n "$root" ]; then
    if [ ! -f "$root/etc/passwd" ]; then
      echo "install.sh: $root has no /etc/passwd: the 'companion' user is left to the image"
      return 0
    fi
    "$@" --prefix "$root"
  else
    "$@"
  fi
}

has_user() {
  if [ -n "$root" ]; then grep -q '^companion:' "$root/etc/passwd" 2>/dev/null; else id companion >/dev/null 2>&1; fi
}

has_group() {
  if [ -n "$root" ]; then grep -q '^companion:' "$root/etc/group" 2>/dev/null; else getent group companion >/dev/null; fi
}

if [ "$action" = uninstall ]; then
  if systemd_here; then
    systemctl disable --now companion.service 2>/dev/null || true
  fi
  rm -f "$unit"
  rm -rf "$opt"
  if has_user; then user_tool userdel companion; fi
  if has_group; then user_tool groupdel companion; fi
  if systemd_here >/dev/null; then systemctl daemon-reload; fi
  if [ "$purge" = 1 ]; then
    rm -rf "$etc" "$root/var/lib/companion" "$root/var/cache/companion"
    echo "install.sh: removed the service, its code, its user, its configuration and its state"
  else
    echo "install.sh: removed the service, its code and its user; kept $etc and $root/var/lib/companion (--purge removes them)"
  fi
  exit 0
fi

if ! has_user; then
  user_tool useradd --system --user-group --home-dir /var/lib/companion --no-create-home \
    --shell /usr/sbin/nologin companion
fi
mkdir -p "$opt" "$etc"
# build from a copy: pip builds in the source tree, which may belong to someone else
stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT
cp -r "$src/companion" "$src/mission" "$src/sitl" "$src/pyproject.toml" "$src/README.md" "$stage/"
if [ ! -x "$opt/.venv/bin/python" ]; then
  "$python" -m venv "${venv_opts[@]}" "$opt/.venv"
fi
# an upgrade replaces the code whatever its version string; the dependencies stay unless changed
"$opt/.venv/bin/python" -m pip uninstall --quiet --yes companion-nav 2>/dev/null || true
"$opt/.venv/bin/python" -m pip install --quiet "$stage"
install -m 0644 "$src/README.md" "$opt/README.md"
if [ ! -f "$etc/config.yaml" ]; then
  install -m 0644 "$src/systemd/config.vehicle.example.yaml" "$etc/config.yaml"
  echo "install.sh: wrote $etc/config.yaml: set the keys it marks MUST, then run companion preflight"
else
  echo "install.sh: kept $etc/config.yaml"
fi
mkdir -p "$(dirname "$unit")"
install -m 0644 "$src/systemd/companion.service" "$unit"
if systemd_here; then
  systemctl daemon-reload
  systemctl enable companion.service
  echo "install.sh: installed; start with: systemctl start companion; logs: journalctl -u companion -f"
else
  echo "install.sh: installed into ${root:-/}"
fi
