#!/usr/bin/env bash
# Thesis Figure 3.2: every method matching the two expert densities of the
# reacher's fingertip (Appendix 3.7.2), 3 seeds, 240k env steps each.
#   scripts/reacher_density.sh CPU [METHOD...]     (default: every method)
# METHOD: firl-fkl firl-rkl firl-js maxent-irl gail f-max-rkl. Seeds by
# SEEDS (default "0 1 2"), densities by DENSITIES (default "gaussian mixture").
# Runs land in runs/reacher-density/<density>-<method>-s<seed> (skipped when
# their summary exists); then
#   python scripts/irl_kl_curves.py runs/reacher-density --out results/curves/firl-reacher-density.png
set -euo pipefail
cpu=${1:?usage: scripts/reacher_density.sh CPU [METHOD...]}
shift
methods=${*:-firl-fkl firl-rkl firl-js maxent-irl gail f-max-rkl}
saferl=${SAFERL:-target/release/saferl}
out=runs/reacher-density
mkdir -p "$out"
# The mixture of two Gaussians at (-R/sqrt 2, -+R/sqrt 2), R = 0.21.
mixture=(--set expert.density.kind=mixture
  --set 'expert.density.means=[[-0.148492, -0.148492], [-0.148492, 0.148492]]')
for density in ${DENSITIES:-gaussian mixture}; do
  for method in $methods; do
    case $method in
      firl-*) config=configs/firl-reacher-trace.toml
              div=(--set "firl.divergence=\"${method#firl-}\"") ;;
      *) config=configs/$method-reacher-trace.toml; div=() ;;
    esac
    extra=()
    [ "$density" = mixture ] && extra=("${mixture[@]}")
    for seed in ${SEEDS:-0 1 2}; do
      run=$out/$density-$method-s$seed
      [ -f "$run.json" ] && continue
      echo "$(date +%T) $run"
      "$saferl" run "$config" --seed "$seed" --cpu "$cpu" --out "$run" --summary "$run.json" \
        --quiet "${div[@]}" "${extra[@]}"
    done
  done
done
