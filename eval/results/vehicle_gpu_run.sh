# One device call: train ours + the four ablation/baseline variants side by side (vmapped, same
# iterations), evaluate everything, benchmark the env. Outputs come back as $OUT/all.tar.
set -o pipefail; python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/orjson*.whl || exit 1
export PYTHONPATH=/tmp/site:$PWD/src PYTHONUNBUFFERED=1
W=$OUT/w; R=$OUT/res; mkdir -p $W $R; nvidia-smi -L; date -u +%T
timeout ${TRAIN_TIMEOUT:-190} python3 train/train_vehicle.py --config full --variants ours,xu,no_filter,direct,no_history,v1_obs --minutes ${TRAIN_MIN:-2.4} \
  --ship-dir $W --log $W/train.jsonl > $W/train.log 2>&1; echo "train rc $?"; grep -o 'iteration=[0-9]*0000 .*wall_s=[0-9.]*' $W/train.log | cut -c1-80; grep -o 'done: iteration [0-9]* in [0-9.]* s' $W/train.log; date -u +%T
timeout ${EVAL_TIMEOUT:-170} python3 eval/vehicle_eval.py --weights-dir $W --n 256 --throughput-n ${THROUGHPUT_N:-4096} --out $R > $R/eval.log 2>&1; echo "eval rc $?"; grep -v '^|' $R/eval.log | tail -22; grep '^| ours\|^| mpc\|^| xu\|^| no_\|^| direct\|^| lqr' $R/eval.log | head -24; date -u +%T
timeout ${BENCH_TIMEOUT:-70} python3 eval/bench_vehicle.py --batches ${BENCH_BATCHES:-4096,65536,1048576} --out $R > $R/bench.log 2>&1; echo "bench rc $?"; tail -4 $R/bench.log; date -u +%T
tar cf $OUT/all.tar -C $OUT w res && rm -rf $W $R
