#!/usr/bin/env bash
# The estimator's accuracy table: renders the four 60 s scenarios and the real-IMU V1_02 flight
# (once; reused when the folder exists), then runs `rpeod euroc` on the folder, stereo and mono.
# Usage: tools/estimator_scenarios.sh [OUT_DIR] (default target/scenarios60); SHARED defaults to ../shared.
# SEEDS="1 2 3" renders every scenario once per seed (folders S-seedN; seed 1 keeps the plain
# name S), so that a result can be judged across noise draws, not on one.
# CONFIG=FILE runs with that configuration; JSON=1 prints `--json` lines (ATE, position NEES,
# residual noise, timings) instead of the table.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/scenarios60}
shared=${RPEOD_SHARED:-../shared}
seeds=${SEEDS:-1}
cargo build --release --quiet
bin=target/release/rpeod
mkdir -p "$out"
for seed in $seeds; do
  for s in vicon-easy vicon-fast hall-easy hall-hard; do
    d="$out/$s"
    [ "$seed" = 1 ] || d="$out/$s-seed$seed"
    [ -d "$d/mav0" ] || "$bin" -q simulate --scenario "$s" --seconds 60 --seed "$seed" --out "$d"
  done
done
imu="$shared/data/imu/V1_02_40s"
[ -d "$out/v1_02_real_imu/mav0" ] || "$bin" -q simulate --imu-from "$imu" \
  --trajectory "$imu/mav0/state_groundtruth_estimate0/data.csv" --seconds 40 --out "$out/v1_02_real_imu"
flags=()
[ -n "${CONFIG:-}" ] && flags+=(--config "$CONFIG")
json=()
[ -n "${JSON:-}" ] && json+=(--json)
"$bin" -q "${flags[@]}" euroc "$out" "${json[@]}" --out "$out/results-stereo" | tee "$out/stereo.txt"
"$bin" -q "${flags[@]}" euroc "$out" --mono "${json[@]}" --out "$out/results-mono" | tee "$out/mono.txt"
