#!/usr/bin/env bash
# Issue 24: learner, loop, weights, pipeline benches, before (3550325) and after, one sitting, interleaved.
set -u
out=/tmp/bench
for round in 1 2; do
for b in learner loop weights pipeline; do
  for side in before after; do
    args=""
    [ "$b" = weights ] && args="--steps 9000"
    env=""
    [ "$b" = learner ] && env="RAYON_NUM_THREADS=1"
    t0=$(date +%s)
    (cd /work/$side && env $env scripts/gains bench $b $args --json > $out/$side-$b-r$round.log 2>&1)
    echo "$round $side $b rc=$? $(( $(date +%s)-t0 ))s: $(tail -1 $out/$side-$b-r$round.log | cut -c1-300)"
  done
done
done
