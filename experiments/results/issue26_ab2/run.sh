#!/usr/bin/env bash
# The remaining benchmarks before (1ee8b46) and after (main) issue 26, alternating sides per benchmark.
. /work/venv/bin/activate
out=/work/ab2
run() {  # name, then the command (run from the side's tree)
  name=$1; shift
  for side in before after; do
    dir=/work/wt_before; [ $side = after ] && dir=/work/main
    echo "== $name $side $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)" >> $out/log.txt
    (cd $dir && PYTHONPATH=$dir:$EXTRA_PATH timeout 900 "$@" > $out/${name}_${side}.txt 2>&1; echo "rc $?" >> $out/${name}_${side}.txt)
  done
}
run e2vid_apgem python experiments/benchmarks/bench_e2vid_apgem.py --parts e2vid,apgem,hz --batches 1,16 --repeats 2 --hz-windows 3
run eventvlad python experiments/benchmarks/bench_eventvlad.py --authors-repo /tmp/auth_alexjunholee+EventVLAD --batches 1,16 --repeats 2 --query-repeats 3
EXTRA_PATH=/tmp/lensdeps run lens python experiments/benchmarks/bench_lens.py --lens-repo /tmp/auth_AdamDHines+LENS --epochs 2 --frames 50
run gem_training python experiments/benchmarks/bench_gem_training.py --refs 3000 --queries 3000 --steps 10 --loop-steps 10
run scale python experiments/benchmarks/bench_scale.py --refs 2000 --queries 2000 --sample-windows 32 --rerank-queries 40
run distributed python experiments/benchmarks/bench_distributed.py --route-seconds 10
run accelerator python experiments/benchmarks/accelerator_check.py --small --batch 4
echo "== evt3 main $(date +%T) load $(cut -d' ' -f1 /proc/loadavg)" >> $out/log.txt
(cd /work/main && PYTHONPATH=/work/main timeout 600 python experiments/benchmarks/bench_evt3.py --repeats 5 --out $out/bench_evt3_quiet.json > $out/evt3_after.txt 2>&1; echo "rc $?" >> $out/evt3_after.txt)
echo "done $(date +%T)" >> $out/log.txt
