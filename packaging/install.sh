#!/bin/sh
# Installs rpeod as a systemd service (README.md, "Running on the vehicle"). Idempotent: a second
# run changes only what differs, and never overwrites an existing /etc/rpeod/config.toml (the new
# default goes beside it as config.toml.new). --destdir stages everything under DIR without root,
# creating no user and touching no running systemd (for tests and packagers).
set -eu

usage() {
    cat <<'EOF'
usage: packaging/install.sh [--prefix DIR] [--destdir DIR] [--model FILE] [--binary FILE]
                            [--unit-dir DIR] [--uninstall]
  --prefix DIR    binary in DIR/bin, docs in DIR/share/doc/rpeod (default /usr/local)
  --destdir DIR   stage under DIR (no root needed; no user created, systemd left alone)
  --model FILE    also install a detector model (ONNX) into /var/lib/rpeod/models/
  --binary FILE   the rpeod binary to install (default target/release/rpeod)
  --unit-dir DIR  where the unit goes (default /etc/systemd/system)
  --uninstall     remove the binary, docs and unit; keep /etc/rpeod, /var/lib/rpeod and the user
EOF
}

root=$(cd "$(dirname "$0")/.." && pwd)
prefix=/usr/local
destdir=
model=
binary=$root/target/release/rpeod
unitdir=/etc/systemd/system
uninstall=no
while [ $# -gt 0 ]; do
    case $1 in
        --prefix) prefix=${2:?--prefix needs a folder}; shift 2 ;;
        --destdir) destdir=${2:?--destdir needs a folder}; shift 2 ;;
        --model) model=${2:?--model needs a file}; shift 2 ;;
        --binary) binary=${2:?--binary needs a file}; shift 2 ;;
        --unit-dir) unitdir=${2:?--unit-dir needs a folder}; shift 2 ;;
        --uninstall) uninstall=yes; shift ;;
        -h | --help) usage; exit 0 ;;
        *) echo "install.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
    esac
done
case $prefix in /*) ;; *) echo "install.sh: --prefix must be absolute: '$prefix'" >&2; exit 2 ;; esac
case $unitdir in /*) ;; *) echo "install.sh: --unit-dir must be absolute: '$unitdir'" >&2; exit 2 ;; esac
if [ -n "$destdir" ]; then
    mkdir -p "$destdir"
    destdir=$(cd "$destdir" && pwd)
elif [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: installing for real needs root (or stage it with --destdir DIR)" >&2
    exit 1
fi

bin=$prefix/bin/rpeod
docdir=$prefix/share/doc/rpeod
unit=$unitdir/rpeod.service
etc=/etc/rpeod
state=/var/lib/rpeod
docs="README.md ARCHITECTURE.md BENCHMARKS.md"
systemd_running() { [ -z "$destdir" ] && [ -d /run/systemd/system ]; }

# put MODE SRC DEST: installs SRC as DEST (under destdir) unless it is already identical.
put() {
    if [ -f "$destdir$3" ] && cmp -s "$2" "$destdir$3"; then
        echo "unchanged  $3"
    else
        install -D -m "$1" "$2" "$destdir$3"
        echo "installed  $3"
    fi
}

if [ "$uninstall" = yes ]; then
    if systemd_running && systemctl is-enabled --quiet rpeod 2>/dev/null; then
        systemctl disable --now rpeod && echo "stopped and disabled rpeod.service"
    fi
    for f in "$bin" "$unit"; do
        if [ -e "$destdir$f" ]; then rm -f "$destdir$f" && echo "removed    $f"; fi
    done
    for d in $docs; do
        if [ -e "$destdir$docdir/$d" ]; then rm -f "$destdir$docdir/$d" && echo "removed    $docdir/$d"; fi
    done
    rmdir "$destdir$docdir" 2>/dev/null && echo "removed    $docdir/" || true
    if systemd_running; then systemctl daemon-reload; fi
    echo "kept       $etc (config) and $state (models, data, state); the rpeod user stays too"
    exit 0
fi

if [ ! -x "$binary" ]; then
    echo "install.sh: no executable '$binary' (run cargo build --release, or pass --binary FILE)" >&2
    exit 1
fi
if [ -n "$model" ] && [ ! -f "$model" ]; then
    echo "install.sh: --model '$model' is not a file" >&2
    exit 1
fi

if [ -z "$destdir" ]; then
    if ! getent group rpeod >/dev/null; then
        groupadd --system rpeod && echo "created    group rpeod"
    fi
    if ! getent passwd rpeod >/dev/null; then
        useradd --system --gid rpeod --home-dir "$state" --no-create-home \
            --shell /usr/sbin/nologin --comment "rpeod onboard service" rpeod
        echo "created    user rpeod"
    fi
    # The unit's SupplementaryGroups= gives these; they are listed here for an interactive login.
    for g in dialout video render; do
        if getent group "$g" >/dev/null && ! id -nG rpeod | tr ' ' '\n' | grep -qx "$g"; then
            usermod -a -G "$g" rpeod && echo "added      rpeod to group $g"
        fi
    done
fi

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

put 755 "$binary" "$bin"
for d in $docs; do put 644 "$root/$d" "$docdir/$d"; done

# The unit names /usr/local; rewrite it for this prefix.
sed -e "s|/usr/local/bin/rpeod|$bin|g" -e "s|/usr/local/share/doc/rpeod|$docdir|g" \
    "$root/packaging/rpeod.service" > "$tmp/rpeod.service"
put 644 "$tmp/rpeod.service" "$unit"

if [ ! -e "$destdir$etc/config.toml" ]; then
    install -D -m 644 "$root/config.toml" "$destdir$etc/config.toml"
    echo "installed  $etc/config.toml (edit it: [source], [mavlink] url, [target] model, [follow])"
elif cmp -s "$root/config.toml" "$destdir$etc/config.toml"; then
    echo "unchanged  $etc/config.toml"
else
    put 644 "$root/config.toml" "$etc/config.toml.new"
    echo "kept       $etc/config.toml (yours; the new default is config.toml.new beside it)"
fi

put 644 "$root/data/yznet.toml" "$state/data/yznet.toml"
if [ -d "$root/data/models" ]; then
    for m in "$root"/data/models/*; do
        if [ -f "$m" ]; then put 644 "$m" "$state/models/$(basename "$m")"; fi
    done
fi
if [ -n "$model" ]; then
    put 644 "$model" "$state/models/$(basename "$model")"
    echo "           set [target] model = \"$state/models/$(basename "$model")\" in $etc/config.toml"
fi

if [ -z "$destdir" ]; then
    chown -R rpeod:rpeod "$state"
    chmod 750 "$state"
    if systemd_running; then
        systemctl daemon-reload
        echo "reloaded   systemd; start with: systemctl enable --now rpeod"
    fi
fi
