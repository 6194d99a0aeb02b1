#!/usr/bin/env bash
# Behaviour fingerprint: hashes of deterministic outputs (simulator folders, VIO trajectories
# stereo and mono, front-end tracks, detector outputs, evaluation and info reports), one
# `name sha256` line each. A refactor that must not change behaviour leaves every line equal:
#
#   tools/fingerprint.sh > before.txt   # on the old commit
#   tools/fingerprint.sh > after.txt    # on the new one
#   diff before.txt after.txt           # empty: byte-identical
#
# Usage: tools/fingerprint.sh [OUT_DIR] (default target/fingerprint). BIN=path/to/rpeod skips
# the build. Needs ../shared (or RPEOD_SHARED) for the real-data lines; without it they read
# `skipped`. Takes a few minutes on two cores.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/fingerprint}
shared=${RPEOD_SHARED:-../shared}
if [ -z "${BIN:-}" ]; then
  cargo build --release --quiet
  BIN=target/release/rpeod
fi
rm -rf "$out"
mkdir -p "$out"

# Hash of every file under a folder (paths relative, sorted), so a folder reads as one line.
hash_dir() { (cd "$1" && find . -type f -print0 | sort -z | xargs -0 sha256sum | sha256sum | cut -c1-64); }
hash_file() { sha256sum "$1" | cut -c1-64; }
line() { printf '%-40s %s\n' "$1" "$2"; }

# Simulated flights: a pinhole flight with target and depth, a fisheye hall flight, a real IMU.
"$BIN" -q simulate --out "$out/sim_vicon" --scenario vicon-easy --seconds 10 --seed 1 --target --depth > /dev/null
line sim.vicon-easy "$(hash_dir "$out/sim_vicon")"
"$BIN" -q simulate --out "$out/sim_hall" --scenario hall-hard --seconds 10 --seed 2 --camera fisheye > /dev/null
line sim.hall-hard-fisheye "$(hash_dir "$out/sim_hall")"
if [ -d "$shared/data/imu/V1_02_40s/mav0" ]; then
  imu="$shared/data/imu/V1_02_40s"
  "$BIN" -q simulate --imu-from "$imu" --trajectory "$imu/mav0/state_groundtruth_estimate0/data.csv" \
    --seconds 12 --out "$out/sim_real_imu" --time-offset-ms 5 > /dev/null
  line sim.v1_02-real-imu "$(hash_dir "$out/sim_real_imu")"
fi

for s in sim_vicon sim_hall sim_real_imu; do
  [ -d "$out/$s" ] || continue
  for mode in stereo mono; do
    flag=()
    [ "$mode" = mono ] && flag=(--mono)
    "$BIN" -q euroc "$out/$s" "${flag[@]}" --out "$out/vio_${s}_$mode" > /dev/null
    line "vio.$s.$mode" "$(hash_file "$out/vio_${s}_$mode/trajectory.tum")"
    line "vio.$s.$mode.imu_rate" "$(hash_file "$out/vio_${s}_$mode/trajectory_imu_rate.tum")"
  done
done

"$BIN" -q track "$out/sim_vicon" --out "$out/tracks_sim.csv" > /dev/null
line track.sim_vicon "$(hash_file "$out/tracks_sim.csv")"

if [ -d "$shared/data/euroc/V1_01_micro" ]; then
  "$BIN" -q track "$shared/data/euroc/V1_01_micro" --out "$out/tracks_v101.csv" > /dev/null
  line track.v1_01_micro "$(hash_file "$out/tracks_v101.csv")"
  "$BIN" -q info "$shared/data/euroc/V1_01_micro" --json > "$out/info.json"
  line info.v1_01_micro "$(hash_file "$out/info.json")"
  "$BIN" -q euroc "$shared/data/euroc/V1_01_micro" --out "$out/vio_v101" > /dev/null
  line vio.v1_01_micro "$(hash_file "$out/vio_v101/trajectory.tum")"
else
  line track.v1_01_micro skipped
fi

if [ -f "$shared/models/yolov5n/yolov5n.onnx" ]; then
  model="$shared/models/yolov5n/yolov5n.onnx"
  "$BIN" -q detect --model "$model" --json "$shared/data/images" > "$out/detect.json"
  line detect.yolov5n.images "$(hash_file "$out/detect.json")"
  "$BIN" -q detect-bench --model "$model" --iters 1 --save-output "$out/yolov5n.raw" > /dev/null
  line detect.yolov5n.raw "$(hash_file "$out/yolov5n.raw")"
  gt="$shared/data/eval/V1_02_rpg"
  "$BIN" -q eval --gt "$gt/stamped_groundtruth.txt" --est "$gt/stamped_traj_estimate.txt" --align se3 --json > "$out/eval.json"
  line eval.v1_02_rpg "$(hash_file "$out/eval.json")"
else
  line detect.yolov5n skipped
fi
for arch in yznet yznet-yolov5 yznet-yolov5-tiny; do
  "$BIN" -q detect-bench --arch "$arch" --size 320 --seed 7 --iters 1 --save-output "$out/$arch.raw" > /dev/null
  line "detect.$arch.raw" "$(hash_file "$out/$arch.raw")"
done
