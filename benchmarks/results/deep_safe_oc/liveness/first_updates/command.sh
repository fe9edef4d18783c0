#!/bin/bash
# mu's entropy over the first 3 iterations (5 trials, HalfCheetah-v5, 2 options): default, DAC init, raw option advantages
cd /work/main
for v in "default" "dac-init --option-head-scale 0.001" "raw-option-adv --norm-option-adv false" "dac-init+raw --option-head-scale 0.001 --norm-option-adv false"; do
  set -- $v; name=$1; shift
  out=/work/s3/liveness/first/$name; rm -rf $out
  nice -n 5 .venv/bin/safevar train deep-safe-oc --env HalfCheetah-v5 --options 2 --psi 0 --trials 5 --total-steps 6144 --tensorboard false --workers 1 --out $out "$@" > $out.log 2>&1
done
