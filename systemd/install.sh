#!/bin/sh
# Install robotd on a Raspberry Pi as a systemd service (run as root; `make install` calls it).
#   - a system user `robotd` in the groups that own the devices (i2c gpio dialout video)
#   - a virtual environment in /opt/robotd/venv with robotd and the Pi extras
#   - /etc/robotd/robotd.toml from systemd/robotd.toml, never overwriting an existing one
#   - /etc/systemd/system/robotd.service, enabled (started at boot)
# DESTDIR installs under another root (packaging, tests); SKIP_USER=1, SKIP_VENV=1 and
# SKIP_SYSTEMCTL=1 leave those steps out.
set -eu
here=$(cd "$(dirname "$0")/.." && pwd)
root=${DESTDIR:-}
python=${PYTHON:-python3}

if [ -z "$root" ] && [ "$(id -u)" -ne 0 ]; then
    echo "robotd install: run as root (sudo make install)" >&2
    exit 1
fi

if [ "${SKIP_USER:-0}" != 1 ]; then
    for group in i2c gpio dialout video; do
        getent group "$group" >/dev/null || groupadd --system "$group"
    done
    if ! id robotd >/dev/null 2>&1; then
        useradd --system --home-dir /var/lib/robotd --no-create-home \
            --shell /usr/sbin/nologin --user-group robotd
    fi
    usermod -a -G i2c,gpio,dialout,video robotd
fi

install -d -m 755 "$root/opt/robotd"
if [ "${SKIP_VENV:-0}" != 1 ]; then
    # System site packages: Picamera2 and libcamera come from Raspberry Pi OS's apt
    # (python3-picamera2), not from PyPI.
    "$python" -m venv --system-site-packages "$root/opt/robotd/venv"
    "$root/opt/robotd/venv/bin/pip" install --quiet --upgrade pip
    "$root/opt/robotd/venv/bin/pip" install --quiet "$here[pi,slam,fleet]"
    # The scan matcher's C sums are an optional extension: without a compiler the install
    # goes on (pip --quiet says nothing), and robotd maps in numpy, three times slower.
    if ! "$root/opt/robotd/venv/bin/python" -c "import services.mapping._bilinear" 2>/dev/null; then
        echo "robotd install: the scan matcher's C sums were not built (no C compiler or Python" \
            "headers): it will run in numpy, about three times slower." \
            "sudo apt install build-essential python3-dev, then install again." >&2
    fi
fi
install -m 644 "$here/README.md" "$root/opt/robotd/README.md"

install -d -m 755 "$root/etc/robotd"
if [ -e "$root/etc/robotd/robotd.toml" ]; then
    echo "robotd install: keeping the existing /etc/robotd/robotd.toml"
    install -m 644 "$here/systemd/robotd.toml" "$root/etc/robotd/robotd.toml.example"
else
    install -m 644 "$here/systemd/robotd.toml" "$root/etc/robotd/robotd.toml"
fi

install -d -m 755 "$root/etc/systemd/system"
install -m 644 "$here/systemd/robotd.service" "$root/etc/systemd/system/robotd.service"
if [ "${SKIP_SYSTEMCTL:-0}" != 1 ]; then
    systemctl daemon-reload
    systemctl enable robotd.service
    echo "robotd installed and enabled: systemctl start robotd; journalctl -u robotd -f -o cat"
fi
