# One GPU call (device `run` tool, carry .whl and .pedclips): PULSE distillation of a direct-PD teacher.
#   bash eval/results/pulse_gpu_run.sh 8.3                 # distil the shipped policy from scratch, 8.3 min
#   RESUME=1 CKPT_SRC=train/checkpoints/pulse_gpu bash eval/results/pulse_gpu_run.sh 8.3   # continue (carry it)
#   TEACHER=path DISTILL_ARGS="--set ..." ...              # another teacher / more DistillConfig overrides
# Brings back $OUT/dckpt/ckpt_*.msgpack (~11 MB), the student $OUT/student.msgpack (~5.4 MB) and the log
# $OUT/pedestrian_distill_log.jsonl. The task policy over a student (PULSE's third stage) runs through
# pedestrian_gpu_run.sh with the student carried (train/checkpoints/... is git-ignored):
#   CKPT_SRC=/nonexistent TRAIN_ARGS="--hierarchy pulse --low-level S --init-policy S --set policy_hidden=512,256
#     --set policy_activation=silu ..." bash eval/results/pedestrian_gpu_run.sh 8
# A call sends at most 64 MiB: tracked ~36 MiB + .whl 23 + .pedclips 5.5. A call that carries a distillation
# checkpoint or the student needs train/checkpoints/pedestrian_startspeed/ckpt_000002441.msgpack (10 MB) moved out of
# the tree; one that carries the student and a pulse checkpoint also eval/results/pedestrian_baseline_no_amp.msgpack
# and eval/results/vehicle_ablation_gpu_s9/ (session 31; put them back after the call, or `git checkout -- PATHS`).
# Session 31's pulse lineage is in git history (pedestrian_runs.md, session 31, says how to restore it).
set -o pipefail
MIN=${1:-8}
source eval/results/device_setup.sh
mkdir -p $OUT/dckpt
if [ "${RESUME:-0}" = 1 ]; then cp ${CKPT_SRC:?}/ckpt_*.msgpack $OUT/dckpt/ || exit 1; fi
TEACHER=${TEACHER:-src/chatdyn/pedestrian/weights/direct_pd.msgpack}
timeout $(python3 -c "print(int($MIN * 60 + 90))") python3 train/distill_pedestrian.py --teacher $TEACHER --config full \
  --ckpt $OUT/dckpt --keep 1 --minutes $MIN ${DISTILL_ARGS:-} --log $OUT/pedestrian_distill_log.jsonl \
  --export $OUT/student.msgpack > $OUT/distill_stdout.log 2>&1
echo "distill rc=$?"
grep -v '^{"action_mse' $OUT/distill_stdout.log | tail -6
head -n 2 $OUT/pedestrian_distill_log.jsonl | cut -c1-400; tail -n 1 $OUT/pedestrian_distill_log.jsonl | cut -c1-400
ls -la $OUT $OUT/dckpt
