#!/usr/bin/env bash
# Install cellsync on a Debian/Ubuntu cell PC from a wheel, as a systemd service; or remove it.
#
#   sudo packaging/install.sh dist/cellsync-0.1.0-py3-none-any.whl
#   sudo packaging/install.sh --uninstall            (keeps /etc/cellsync and the journal)
#   sudo packaging/install.sh --uninstall --purge    (removes them too)
#
# What it makes (under --root DIR for a staging tree, DESTDIR-style; then nothing outside
# DIR is touched: no user is created, no unit enabled, which the target's first boot or
# package manager does from the files written here):
#   /opt/cellsync                       a virtual environment holding the wheel
#   /usr/bin/cellsync                   a link to /opt/cellsync/bin/cellsync
#   /usr/lib/sysusers.d/cellsync.conf   the cellsync system user and group (systemd-sysusers)
#   /usr/lib/tmpfiles.d/cellsync.conf   /etc/cellsync's group and modes (systemd-tmpfiles)
#   /etc/systemd/system/cellsync.service  the unit (ExecStart=/usr/bin/cellsync serve ...)
#   /etc/cellsync/cell.toml             the example cell file, root:cellsync 0640 (kept)
#   /etc/cellsync/api-token             a random token, root:cellsync 0640 (kept)
#   /usr/share/doc/cellsync/README.md and /usr/share/man/man1/cellsync.1 (if built)
# On the live system (no --root) it then creates the user and group, reloads systemd and
# enables the unit (not started: edit /etc/cellsync/cell.toml first, then
# `systemctl start cellsync`).
#
# cellsync is not a safety device: e-stops and safety-rated interlocks stay in hardware.
set -euo pipefail

root=""
wheel=""
uninstall=0
purge=0
python=python3
usage() { sed -n '2,6p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --root) root="${2:?--root needs a directory}"; shift 2 ;;
        --python) python="${2:?--python needs an interpreter}"; shift 2 ;;
        --uninstall) uninstall=1; shift ;;
        --purge) purge=1; shift ;;
        -h|--help) usage ;;
        -*) echo "install.sh: unknown option $1" >&2; usage ;;
        *) wheel="$1"; shift ;;
    esac
done
here="$(cd "$(dirname "$0")" && pwd)"
live=0
[ -z "$root" ] && live=1
root="${root%/}"
opt="$root/opt/cellsync"
etc="$root/etc/cellsync"
unit="$root/etc/systemd/system/cellsync.service"

say() { echo "install.sh: $*"; }

if [ "$uninstall" = 1 ]; then
    if [ "$live" = 1 ] && command -v systemctl >/dev/null 2>&1; then
        systemctl disable --now cellsync.service 2>/dev/null || true
    fi
    rm -f "$unit" "$root/usr/bin/cellsync" "$root/usr/lib/sysusers.d/cellsync.conf" \
        "$root/usr/lib/tmpfiles.d/cellsync.conf" "$root/usr/share/man/man1/cellsync.1"
    rm -rf "$opt" "$root/usr/share/doc/cellsync"
    if [ "$purge" = 1 ]; then
        rm -rf "$etc" "$root/var/lib/cellsync"
        if [ "$live" = 1 ] && id cellsync >/dev/null 2>&1; then
            userdel cellsync 2>/dev/null || true
        fi
        say "removed, with /etc/cellsync and the journal"
    else
        say "removed; /etc/cellsync and /var/lib/cellsync (the journal) are kept (--purge removes them)"
    fi
    if [ "$live" = 1 ] && command -v systemctl >/dev/null 2>&1; then
        systemctl daemon-reload
    fi
    exit 0
fi

[ -n "$wheel" ] || { echo "install.sh: give the wheel to install (pip wheel --no-deps . -w dist)" >&2; exit 2; }
[ -f "$wheel" ] || { echo "install.sh: $wheel: no such file" >&2; exit 2; }
if [ "$live" = 1 ] && [ "$(id -u)" != 0 ]; then
    echo "install.sh: run as root (or give --root DIR for a staging tree)" >&2
    exit 2
fi

say "virtual environment $opt"
mkdir -p "$root/opt"
"$python" -m venv --clear "$opt"
"$opt/bin/pip" install --quiet --upgrade pip
"$opt/bin/pip" install --quiet "$wheel"
mkdir -p "$root/usr/bin"
ln -sfn /opt/cellsync/bin/cellsync "$root/usr/bin/cellsync"

say "user and group (sysusers.d)"
mkdir -p "$root/usr/lib/sysusers.d"
cat > "$root/usr/lib/sysusers.d/cellsync.conf" <<'EOF'
# cellsync's daemon: its own system user; operators join the group for the control socket.
u cellsync - "cellsync daemon" /var/lib/cellsync
EOF

# the configuration's group and modes, set by systemd-tmpfiles (at boot, and below on the
# live system): a staged tree cannot name a group that exists only on the target
mkdir -p "$root/usr/lib/tmpfiles.d"
cat > "$root/usr/lib/tmpfiles.d/cellsync.conf" <<'EOF'
# cellsync: the daemon reads its cell file and token through its group; nobody else does.
z /etc/cellsync 0750 root cellsync -
z /etc/cellsync/cell.toml 0640 root cellsync -
z /etc/cellsync/api-token 0640 root cellsync -
EOF

say "unit $unit"
mkdir -p "$(dirname "$unit")"
install -m 0644 "$here/cellsync.service" "$unit"

say "configuration $etc"
install -d -m 0750 "$etc"
example="$("$opt/bin/python" -c 'import gateway.config.packaged as p, pathlib; print(pathlib.Path(p.__file__).parent / "examples" / "cell.toml")')"
[ -e "$etc/cell.toml" ] || install -m 0640 "$example" "$etc/cell.toml"
if [ ! -e "$etc/api-token" ]; then
    (umask 077; "$opt/bin/python" -c 'import secrets; print(secrets.token_urlsafe(32))' > "$etc/api-token")
    chmod 0640 "$etc/api-token"
fi

say "documentation"
install -d "$root/usr/share/doc/cellsync" "$root/usr/share/man/man1"
[ -f "$here/../README.md" ] && install -m 0644 "$here/../README.md" "$root/usr/share/doc/cellsync/README.md"
[ -f "$here/cellsync.1" ] && install -m 0644 "$here/cellsync.1" "$root/usr/share/man/man1/cellsync.1"

if [ "$live" = 1 ]; then
    systemd-sysusers /usr/lib/sysusers.d/cellsync.conf
    systemd-tmpfiles --create /usr/lib/tmpfiles.d/cellsync.conf
    systemctl daemon-reload
    systemctl enable cellsync.service
    say "installed: edit /etc/cellsync/cell.toml, check it (cellsync config check), then systemctl start cellsync"
else
    say "staged under $root (the user, group and unit take effect on the target)"
fi
