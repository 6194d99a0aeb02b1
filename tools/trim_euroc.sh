#!/usr/bin/env bash
# Makes a moving-start copy of a EuRoC ASL folder: keeps only the rows with timestamp >= t0 in
# cam0/cam1/imu0/ground-truth data.csv and symlinks the image folders and the yaml files (the
# reader only opens the images data.csv lists). Every simulated scenario starts with 1 s at rest;
# this is how the monocular moving-start initialisation is benchmarked.
# Usage: tools/trim_euroc.sh SRC DST SECONDS_AFTER_FIRST_FRAME
set -euo pipefail
src=$(realpath "$1"); dst=$2; skip_s=$3
[ -f "$src/mav0/cam0/data.csv" ] || { echo "no $src/mav0/cam0/data.csv" >&2; exit 2; }
first=$(awk -F, '!/^#/ {print $1; exit}' "$src/mav0/cam0/data.csv")
t0=$(awk -v f="$first" -v s="$skip_s" 'BEGIN { printf "%.0f", f + s * 1e9 }')
mkdir -p "$dst/mav0"
[ -f "$src/mav0/body.yaml" ] && ln -sf "$src/mav0/body.yaml" "$dst/mav0/body.yaml"
for d in cam0 cam1 imu0 state_groundtruth_estimate0; do
  [ -d "$src/mav0/$d" ] || continue
  mkdir -p "$dst/mav0/$d"
  for f in "$src/mav0/$d"/*.yaml; do ln -sf "$f" "$dst/mav0/$d/"; done
  [ -d "$src/mav0/$d/data" ] && ln -sfn "$src/mav0/$d/data" "$dst/mav0/$d/data"
  # Integer compare on the first 19 digits (ns timestamps fit, awk's doubles do not need to).
  awk -F, -v t0="$t0" '/^#/ {print; next} { if (length($1) > length(t0) || (length($1) == length(t0) && $1 >= t0)) print }' \
    "$src/mav0/$d/data.csv" > "$dst/mav0/$d/data.csv"
done
echo "$dst: from $t0 ns ($skip_s s after $first)"
