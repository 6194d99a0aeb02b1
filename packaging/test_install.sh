#!/bin/sh
# Test of install.sh into a --destdir temp dir (no root): files present, the unit rewritten for
# the prefix and verifiable there, config.toml kept on a second run, --uninstall removing the
# binary, docs and unit but keeping /etc/rpeod and /var/lib/rpeod. Called by check_unit.sh.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
t=$(mktemp -d)
trap 'rm -rf "$t"' EXIT
fail() { echo "test_install: FAIL: $*" >&2; exit 1; }

# A stand-in binary and model: the test is about the install, not the build.
printf '#!/bin/sh\necho rpeod stub\n' > "$t/rpeod"
chmod 755 "$t/rpeod"
printf 'not really onnx\n' > "$t/det.onnx"
d=$t/root
run() { sh "$here/install.sh" --destdir "$d" --prefix /opt/rpeod --binary "$t/rpeod" "$@"; }

run --model "$t/det.onnx" > "$t/first.log" || fail "first install failed: $(cat "$t/first.log")"
for f in opt/rpeod/bin/rpeod etc/rpeod/config.toml etc/systemd/system/rpeod.service \
    var/lib/rpeod/data/yznet.toml var/lib/rpeod/models/det.onnx \
    opt/rpeod/share/doc/rpeod/README.md opt/rpeod/share/doc/rpeod/ARCHITECTURE.md \
    opt/rpeod/share/doc/rpeod/BENCHMARKS.md; do
    [ -f "$d/$f" ] || fail "missing /$f"
done
[ -x "$d/opt/rpeod/bin/rpeod" ] || fail "binary not executable"
u=$d/etc/systemd/system/rpeod.service
grep -qx 'ExecStart=/opt/rpeod/bin/rpeod run --config /etc/rpeod/config.toml' "$u" \
    || fail "ExecStart not rewritten for the prefix"
grep -qx 'Documentation=file:///opt/rpeod/share/doc/rpeod/README.md' "$u" \
    || fail "Documentation= not rewritten for the prefix"
grep -v "^#" "$u" | grep -q /usr/local && fail "the unit still names /usr/local"

# The installed unit verifies against the staged root (with the host's own target units).
if command -v systemd-analyze >/dev/null; then
    mkdir -p "$d/usr/lib/systemd"
    cp -r /usr/lib/systemd/system "$d/usr/lib/systemd/"
    systemd-analyze verify --root="$d" rpeod.service || fail "systemd-analyze verify of the installed unit"
fi

# Second run: idempotent, the operator's config kept and the new default beside it.
echo '# edited by the operator' >> "$d/etc/rpeod/config.toml"
cp "$d/etc/rpeod/config.toml" "$t/edited.toml"
run > "$t/second.log" || fail "second install failed: $(cat "$t/second.log")"
cmp -s "$d/etc/rpeod/config.toml" "$t/edited.toml" || fail "config.toml overwritten"
[ -f "$d/etc/rpeod/config.toml.new" ] || fail "no config.toml.new beside an edited config"
grep -q '^installed  /opt/rpeod/bin/rpeod' "$t/second.log" && fail "second run reinstalled the binary"
grep -q '^unchanged  /opt/rpeod/bin/rpeod' "$t/second.log" || fail "second run did not report the binary unchanged"

run --uninstall > "$t/uninstall.log" || fail "uninstall failed: $(cat "$t/uninstall.log")"
for f in opt/rpeod/bin/rpeod etc/systemd/system/rpeod.service opt/rpeod/share/doc/rpeod; do
    [ -e "$d/$f" ] && fail "uninstall left /$f"
done
for f in etc/rpeod/config.toml var/lib/rpeod/data/yznet.toml var/lib/rpeod/models/det.onnx; do
    [ -f "$d/$f" ] || fail "uninstall removed /$f (state must stay)"
done
echo "test_install: ok"
