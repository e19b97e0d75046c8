# One device call: a sweep of `ours` env settings trained side by side (one vmapped program, equal
# iterations), then (unless EVAL_TIMEOUT=0) the eval tables of each (learned rows only: the classical rows do not depend on
# the policy and are in vehicle_gpu.md). Outputs come back as $OUT/sweep.tar.
#   SWEEP="ours@termination_penalty=-60,ours@termination_penalty=-200" SET="--set env.tau_future=20" \
#     ITER=26000 MIN=5.2 bash eval/results/vehicle_gpu_sweep.sh      (carry .whl)
#   BENCH=1 ... then the env benchmark (eval/bench_vehicle.py at batch 4 k, 64 k, 1 M; ~70 s) into $OUT/w/bench
set -o pipefail; python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/orjson*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1
W=$OUT/w; mkdir -p $W; nvidia-smi -L; date -u +%T
timeout $(python3 -c "print(int(${MIN:-5} * 60 + 90))") python3 train/train_vehicle.py --config full --variants "$SWEEP" ${SET:-} \
  --iterations ${ITER:-20000} --minutes ${MIN:-5} --ship-dir $W --log $W/train.jsonl > $W/train.log 2>&1; echo "train rc $?"
grep -o 'done: iteration [0-9]* in [0-9.]* s' $W/train.log; date -u +%T
i=0; [ "${EVAL_TIMEOUT:-60}" = 0 ] && SWEEP=  # EVAL_TIMEOUT=0: weights only (evaluate them on CPU)
for v in ${SWEEP//,/ }; do
  i=$((i+1)); D=$W/e$i; mkdir -p $D; cp "$W/$v.msgpack" $D/ours.msgpack; echo "== e$i = $v"
  timeout ${EVAL_TIMEOUT:-60} python3 eval/vehicle_eval.py --weights-dir $D --skip pure_pursuit,stanley,lqr,ilqr,mpc --n 256 \
    --throughput-n 4096 --out $D > $D/eval.log 2>&1; echo "eval rc $?"; grep '^| ours' $D/eval.log | head -8; rm $D/ours.msgpack
done; date -u +%T
if [ "${BENCH:-0}" = 1 ]; then mkdir -p $W/bench
  timeout 120 python3 eval/bench_vehicle.py --batches 4096,65536,1048576 --out $W/bench > $W/bench/bench.log 2>&1
  echo "bench rc $?"; tail -5 $W/bench/bench.log; date -u +%T; fi
tar cf $OUT/sweep.tar -C $OUT w && rm -rf $W
