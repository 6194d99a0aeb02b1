#!/bin/sh
# CI check of the systemd unit: sandbox exposure at most 3.5 by systemd-analyze's offline rating,
# `systemd-analyze verify` clean, and install.sh tested into a temp --destdir. Installs nothing on
# the host. Needs systemd-analyze (Debian package: systemd).
set -eu
here=$(cd "$(dirname "$0")" && pwd)
unit=$here/rpeod.service
max=3.5
command -v systemd-analyze >/dev/null || { echo "check_unit: systemd-analyze not found (Debian package systemd)" >&2; exit 1; }

out=$(systemd-analyze security --offline=yes "$unit" 2>&1) || { echo "$out" >&2; exit 1; }
level=$(printf '%s\n' "$out" | sed -n 's/.*Overall exposure level for rpeod.service: \([0-9.]*\).*/\1/p')
[ -n "$level" ] || { echo "$out" >&2; echo "check_unit: no overall exposure in the output" >&2; exit 1; }
echo "check_unit: exposure $level (at most $max)"
if ! awk -v l="$level" -v m="$max" 'BEGIN { exit !(l <= m) }'; then
    printf '%s\n' "$out" | grep '✗' >&2 || true
    echo "check_unit: FAIL: exposure $level above $max" >&2
    exit 1
fi

# verify resolves ExecStart=, so run it against a temp root holding a stand-in binary at the
# unit's path and the host's own target units.
r=$(mktemp -d)
trap 'rm -rf "$r"' EXIT
mkdir -p "$r/usr/local/bin" "$r/etc/systemd/system" "$r/usr/lib/systemd"
printf '#!/bin/sh\n' > "$r/usr/local/bin/rpeod"
chmod 755 "$r/usr/local/bin/rpeod"
cp "$unit" "$r/etc/systemd/system/rpeod.service"
cp -r /usr/lib/systemd/system "$r/usr/lib/systemd/"
v=$(systemd-analyze verify --root="$r" rpeod.service 2>&1) || { echo "$v" >&2; echo "check_unit: FAIL: verify" >&2; exit 1; }
[ -z "$v" ] || { echo "$v" >&2; echo "check_unit: FAIL: verify printed warnings" >&2; exit 1; }
echo "check_unit: verify clean"

sh "$here/test_install.sh"
