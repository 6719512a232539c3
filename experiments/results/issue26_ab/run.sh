#!/usr/bin/env bash
# Benchmarks before (1ee8b46) and after (main) issue 26, alternating sides per benchmark.
. /work/venv/bin/activate
out=/work/ab
run() {  # name, then the command (run from the side's tree)
  name=$1; shift
  for side in before after; do
    dir=/work/wt_before; [ $side = after ] && dir=/work/main
    echo "== $name $side $(date +%T)" >> $out/log.txt
    (cd $dir && PYTHONPATH=$dir timeout 600 "$@" > $out/${name}_${side}.txt 2>&1; echo "rc $?" >> $out/${name}_${side}.txt)
  done
}
run ecdpt python experiments/benchmarks/bench_ecdpt.py --part model --batches 1 32 --seconds 4
run superevent python experiments/benchmarks/bench_superevent.py --batches 1,16 --repeats 3
run representations python experiments/benchmarks/bench_representations.py --events 2000000 --repeats 3
run rerank python experiments/benchmarks/rerank_speed.py --batch 16 --repeats 2 --out /tmp/ab_rerank_$RANDOM
run depth python experiments/benchmarks/depth_speed.py --reps 3 --batches 1,8
run localize python experiments/benchmarks/bench_localize.py --small --methods global,eventgem --windows 8 --rounds 2
echo "done $(date +%T)" >> $out/log.txt
