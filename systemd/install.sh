#!/usr/bin/env bash
# Install slopemap on a site edge computer (Debian/Ubuntu with systemd), as root:
#   sudo systemd/install.sh            # from a checkout of the repository
# Creates the `slopemap` user (in `dialout` for the serial devices), a venv at /opt/slopemap/venv with
# the package, /etc/slopemap/slopemap.toml (from the example, if none exists), the systemd unit and the
# udev rules, then enables the service. Safe to run again to upgrade: the config is never overwritten.
# DESTDIR=/some/root installs into a staging tree instead (no user, no systemctl): used by the tests.
set -euo pipefail
src="$(cd "$(dirname "$0")/.." && pwd)"
root="${DESTDIR:-}"
prefix="$root/opt/slopemap"
python="${PYTHON:-python3}"

if [ -z "$root" ]; then
    [ "$(id -u)" = 0 ] || { echo "install.sh: run as root (sudo)" >&2; exit 1; }
    getent group dialout >/dev/null || groupadd --system dialout
    id slopemap >/dev/null 2>&1 || useradd --system --home-dir /var/lib/slopemap --no-create-home \
        --shell /usr/sbin/nologin --groups dialout slopemap
    usermod -a -G dialout slopemap
fi

install -d "$prefix" "$root/etc/slopemap" "$root/etc/systemd/system" "$root/etc/udev/rules.d"
[ -x "$prefix/venv/bin/python" ] || "$python" -m venv "$prefix/venv"
"$prefix/venv/bin/python" -m pip install --quiet --upgrade pip
# The wheel, not the checkout: it carries the scenarios and the example config (`slopemap demo` runs on
# the site computer), and nothing of the checkout is needed afterwards. Built from a copy of the tree,
# so that the build leaves no build/ or *.egg-info (owned by root) in the checkout.
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
tar -C "$src" --exclude=./.git --exclude=./.venv --exclude=./build --exclude=./dist --exclude=./demo-data \
    --exclude='*.egg-info' --exclude=__pycache__ -cf - . | { mkdir "$work/src" && tar -C "$work/src" -xf -; }
"$prefix/venv/bin/python" -m pip wheel --quiet --no-deps -w "$work/dist" "$work/src"
wheel="$(echo "$work"/dist/slopemap-*.whl)"
[ -f "$wheel" ] || { echo "install.sh: building the wheel gave no slopemap-*.whl" >&2; exit 1; }
"$prefix/venv/bin/python" -m pip install --quiet ${PIP_EXTRA_ARGS:-} "$wheel"
# An upgrade from a newer checkout keeps the version number: replace the package's files regardless.
"$prefix/venv/bin/python" -m pip install --quiet --no-deps --force-reinstall "$wheel"
install -m 0644 "$src/README.md" "$prefix/README.md"
if [ ! -e "$root/etc/slopemap/slopemap.toml" ]; then
    sed -e 's#^data_dir = .*#data_dir = "/var/lib/slopemap"#' "$src/fixtures/slopemap.toml" \
        > "$root/etc/slopemap/slopemap.toml"
    chmod 0640 "$root/etc/slopemap/slopemap.toml"
    echo "install.sh: wrote /etc/slopemap/slopemap.toml from the example: edit it (imu.port, mavlink.url, ...)"
fi
install -m 0644 "$src/systemd/slopemap.service" "$root/etc/systemd/system/slopemap.service"
install -m 0644 "$src/systemd/99-slopemap.rules" "$root/etc/udev/rules.d/99-slopemap.rules"

if [ -z "$root" ]; then
    chgrp slopemap /etc/slopemap/slopemap.toml
    udevadm control --reload-rules && udevadm trigger --subsystem-match=tty || true
    systemctl daemon-reload
    systemctl enable slopemap.service
    "$prefix/venv/bin/slopemap" check-config /etc/slopemap/slopemap.toml \
        && systemctl restart slopemap.service \
        || echo "install.sh: fix the config, then: systemctl start slopemap" >&2
fi
echo "install.sh: installed into ${root:-/} (venv $prefix/venv)"
