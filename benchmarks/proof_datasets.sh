#!/usr/bin/env bash
# The CPU proof on the demo and on the two standing extra simulated datasets
# (docs/aquabev.md, "Robustness to an unseen site"): simulate, build, validate, then
# `aquabev benchmark` the prior and CONFIGS (default: tiny_pretrained) with 3 seeds on each.
# The datasets' seeds and lengths were fixed before any of them was built; do not change them.
#
#   benchmarks/proof_datasets.sh ROOT [CONFIGS] [SEEDS]
#
# ROOT/<dataset>/{raw,targets} and ROOT/<dataset>/proof (the benchmark's tables). Resumes: a
# built session and a finished entry x seed are reused. A seed of tiny_pretrained took about
# 1,900 CPU s on the demo at 5 epochs (training, evaluation, shuffle test); it now trains 10.
set -euo pipefail
ROOT=${1:?usage: proof_datasets.sh ROOT [CONFIGS] [SEEDS]}
CONFIGS=${2:-prior,tiny_pretrained}
SEEDS=${3:-0,1,2}

# name | scenes per session | seconds per scene | synth seed
DATASETS=(
  "demo 2 30 0"
  "sim_s1_1x40 1 40 1"
  "sim_s2_2x30 2 30 2"
)

for spec in "${DATASETS[@]}"; do
  read -r name scenes seconds seed <<<"$spec"
  raw="$ROOT/$name/raw" targets="$ROOT/$name/targets"
  if [ ! -f "$raw/manifest.json" ]; then
    uscenes-tools synth --out "$raw" --sessions 2-8 --scenes-per-session "$scenes" --seconds "$seconds" \
      --seed "$seed" --no-progress
  fi
  uscenes-tools build-targets --session all --raw-root "$raw" --out "$targets"
  for s in 02 03 04 05 06 07 08; do uscenes-tools validate "$targets/session_$s"; done
  aquabev benchmark --shards "$targets" --configs "$CONFIGS" --seeds "$SEEDS" --out "$ROOT/$name/proof" \
    --no-progress
done
