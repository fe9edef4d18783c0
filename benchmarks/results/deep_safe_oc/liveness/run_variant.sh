#!/bin/bash
# usage: run_variant.sh NAME [extra flags...]; HalfCheetah-v5, 2 options, 5 trials, 300k steps, psi 0
cd /work/main
name=$1; shift
out=/work/s3/liveness/runs/$name
echo "$(date -Is) start $name $*" >> /work/s3/liveness/runs/timeline.log
nice -n 5 .venv/bin/safevar train deep-safe-oc --env HalfCheetah-v5 --options 2 --psi 0 --trials 5 \
  --total-steps 300000 --tensorboard false --workers 1 --out $out "$@" > /work/s3/liveness/runs/$name.log 2>&1
echo "$(date -Is) end $name rc=$?" >> /work/s3/liveness/runs/timeline.log
