#!/usr/bin/env bash
# Install (or update) vscbf as a systemd service on a Debian-like robot PC. Idempotent:
# each step checks what is there and changes only what differs.
#
#   sudo deploy/install.sh              install and enable (start with --now)
#   deploy/install.sh --dry-run         print what it would do; changes nothing, needs no root
#
# Options:
#   --dry-run        print the commands instead of running them
#   --prefix DIR     where the virtual environment goes (default /opt/vscbf)
#   --now            also (re)start the service
#   --no-enable      install, but do not enable the service
#
# Steps: 1 user and groups, 2 virtual environment, 3 configuration, 4 systemd unit,
# 5 udev rule for the RealSense D435i (8086:0b3a), 6 enable.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
src="$(dirname "$here")"

prefix=/opt/vscbf
dry_run=0
start_now=0
enable=1
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) dry_run=1 ;;
    --prefix) [ $# -ge 2 ] || { echo "install.sh: --prefix needs a directory" >&2; exit 2; }
              prefix="$2"; shift ;;
    --now) start_now=1 ;;
    --no-enable) enable=0 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "install.sh: unknown option '$1' (known: --dry-run, --prefix DIR, --now, --no-enable)" >&2
       exit 2 ;;
  esac
  shift
done
case "$prefix" in
  /*) ;;
  *) echo "install.sh: --prefix must be an absolute path, got '$prefix'" >&2; exit 2 ;;
esac

user=vscbf
groups=(plugdev video)
venv="$prefix/venv"
etc_dir=/etc/vscbf
config="$etc_dir/vscbf.toml"
unit_dir=/etc/systemd/system
unit="$unit_dir/vscbf.service"
udev_rule=/etc/udev/rules.d/99-vscbf-realsense.rules
state_dir=/var/lib/vscbf

if [ "$dry_run" -eq 0 ] && [ "$(id -u)" -ne 0 ]; then
  echo "install.sh: run as root (sudo), or with --dry-run to see what it would do" >&2
  exit 1
fi

step() { printf '==> %s\n' "$*"; }
note() { printf '    %s\n' "$*"; }
# Every change goes through run: printed with --dry-run, executed otherwise.
run() {
  if [ "$dry_run" -eq 1 ]; then
    printf '    +'; printf ' %q' "$@"; printf '\n'
  else
    "$@"
  fi
}
# Write stdin to a file (mode $2) if its content differs; print the diff in a dry run.
install_text() {
  local dest="$1" mode="$2" tmp
  tmp="$(mktemp)"
  cat >"$tmp"
  if [ -f "$dest" ] && cmp -s "$tmp" "$dest"; then
    note "$dest is up to date"
  elif [ "$dry_run" -eq 1 ]; then
    printf '    + install -D -m %s <generated> %s\n' "$mode" "$dest"
    if [ "$(wc -l <"$tmp")" -le 20 ]; then
      sed 's/^/    | /' "$tmp"
    else
      printf '    | (%s lines)\n' "$(wc -l <"$tmp")"
    fi
  else
    install -D -m "$mode" "$tmp" "$dest"
    note "wrote $dest"
  fi
  rm -f "$tmp"
}

[ "$dry_run" -eq 1 ] && echo "install.sh: dry run, nothing will be changed"

# 1 ---------------------------------------------------------------------------------
step "1/6 user '$user' and groups ${groups[*]}"
for g in "${groups[@]}"; do
  if getent group "$g" >/dev/null; then
    note "group $g exists"
  else
    run groupadd --system "$g"
  fi
done
if id -u "$user" >/dev/null 2>&1; then
  note "user $user exists"
else
  run useradd --system --user-group --home-dir "$state_dir" --no-create-home \
    --shell /usr/sbin/nologin --comment "vscbf visual-servoing service" "$user"
fi
missing_groups=()
for g in "${groups[@]}"; do
  id -nG "$user" 2>/dev/null | tr ' ' '\n' | grep -qx "$g" || missing_groups+=("$g")
done
if [ "${#missing_groups[@]}" -gt 0 ]; then
  run usermod --append --groups "$(IFS=,; echo "${missing_groups[*]}")" "$user"
else
  note "user $user is in ${groups[*]}"
fi

# 2 ---------------------------------------------------------------------------------
step "2/6 virtual environment $venv with vscbf from $src"
py=""
for cand in python3.11 python3.12 python3.13 python3; do
  if command -v "$cand" >/dev/null 2>&1 &&
     "$cand" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
    py="$(command -v "$cand")"; break
  fi
done
if [ -z "$py" ]; then
  echo "install.sh: needs Python >= 3.11 (apt-get install python3 python3-venv)" >&2
  [ "$dry_run" -eq 1 ] || exit 1
  py=python3
fi
if [ -x "$venv/bin/python" ]; then
  note "$venv exists"
else
  run "$py" -m venv "$venv"
fi
# A regular (not editable) install: the service must not run code from a checkout
# that someone is editing.
run "$venv/bin/python" -m pip install --quiet --upgrade "$src"
run install -D -m 0644 "$src/deploy/README.md" "$prefix/share/README.md"
run install -D -m 0644 "$src/deploy/zenoh-dashboard.json5" "$prefix/share/zenoh-dashboard.json5"

# 3 ---------------------------------------------------------------------------------
step "3/6 configuration $config"
run install -d -m 0750 -o root -g "$user" "$etc_dir"
# core.toml: the defaults that vscbf.toml extends (replaced on every install);
# vscbf.toml: the site's set-up, from config/ur3-d435i.toml (kept once it exists)
run install -m 0640 -o root -g "$user" "$src/config/core.toml" "$etc_dir/core.toml"
if [ -f "$config" ]; then
  note "$config exists, kept"
else
  run install -m 0640 -o root -g "$user" "$src/config/ur3-d435i.toml" "$config"
  note "edit rtde.host and the marker ids in $config"
fi
# The shipped vscbf.toml listens on tls/0.0.0.0:7447 with mutual TLS: the service's
# certificate goes here (the service refuses to start, exit 2, until it is in place).
run install -d -m 0750 -o root -g "$user" "$etc_dir/certs"
if [ ! -f "$etc_dir/certs/service.pem" ]; then
  note "install ca.pem, service.pem and service.key (vscbf certs init, on another PC) in $etc_dir/certs: see $prefix/share/README.md, 'Security'"
fi

# 4 ---------------------------------------------------------------------------------
step "4/6 systemd unit $unit"
sed "s#/opt/vscbf#$prefix#g" "$here/vscbf.service" | install_text "$unit" 0644

# 5 ---------------------------------------------------------------------------------
step "5/6 udev rule $udev_rule (RealSense D435i 8086:0b3a)"
install_text "$udev_rule" 0644 <<'EOF'
# Intel RealSense D435i (USB 8086:0b3a), for the vscbf service (installed by deploy/install.sh).
# libusb (pyrealsense2 wheels) opens /dev/bus/usb/BBB/DDD: group plugdev.
SUBSYSTEM=="usb", ENV{DEVTYPE}=="usb_device", ATTR{idVendor}=="8086", ATTR{idProduct}=="0b3a", MODE="0660", GROUP="plugdev"
# Kernel-backend builds use the video and IMU nodes.
SUBSYSTEM=="video4linux", ATTRS{idVendor}=="8086", ATTRS{idProduct}=="0b3a", MODE="0660", GROUP="video"
SUBSYSTEM=="hidraw", ATTRS{idVendor}=="8086", ATTRS{idProduct}=="0b3a", MODE="0660", GROUP="plugdev"
EOF
if command -v udevadm >/dev/null 2>&1; then
  run udevadm control --reload-rules
  run udevadm trigger --action=add --subsystem-match=usb --attr-match=idVendor=8086
else
  note "udevadm not found: replug the camera after installing the rule"
fi

# 6 ---------------------------------------------------------------------------------
step "6/6 enable vscbf.service"
if command -v systemctl >/dev/null 2>&1; then
  run systemctl daemon-reload
  if [ "$enable" -eq 1 ]; then
    run systemctl enable vscbf.service
  else
    note "not enabled (--no-enable)"
  fi
  if [ "$start_now" -eq 1 ]; then
    run systemctl restart vscbf.service
  else
    note "start it with: systemctl start vscbf.service; follow it with: journalctl -u vscbf -f"
  fi
else
  note "systemctl not found: install the unit on a systemd host"
fi

[ "$dry_run" -eq 1 ] && echo "install.sh: dry run done, nothing was changed"
exit 0
