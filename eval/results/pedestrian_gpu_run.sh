# One GPU call (device `run` tool, carry .whl and .pedclips): pedestrian PPO + AMP, full config.
#   bash eval/results/pedestrian_gpu_run.sh 3.4          # from scratch, 3.4 min of training
#   RESUME=1 bash eval/results/pedestrian_gpu_run.sh 8   # continue from train/checkpoints/pedestrian (git-ignored:
#                                                        # commit the checkpoint with git add -f so it travels)
#   TRAIN_ARGS="--task-warmup 150" ...  # extra train_pedestrian.py options
#   The speed-consistent lineage (session 24; its checkpoint is the one the tree holds), every option every call:
#   RESUME=1 CKPT_SRC=train/checkpoints/pedestrian_startspeed TRAIN_ARGS="--disc-replay 16 --env max_deviation=3.0
#     --set expert_sampling=mixed --env init_sampling=clip --env path_start_speed=mixed --env hold_start_speed=true
#     --env clip_time_scales=0.8,1.25 --env init_max_speed=3.0 --set mirror_weight=0.05" EVAL=1 ... 6.3
#   (session 25 added hold_start_speed and clip_time_scales: frame starts' paths hold their start speed for a first
#   segment, and the training library also plays every clip at 0.8x and 1.25x, which fills 1.8-2.8 m/s; iterations
#   1-899 had neither; session 26 trained 900-1993 with them; session 27 added init_max_speed (no starts from the 1.25x
#   runs at 4.4 m/s, which fell) and the mirror loss for 1994-3276 and shipped 2441, whose checkpoint the tree holds)
#   Hierarchical control (two stages; each stage's $OUT/ckpt goes to its own train/checkpoints/ folder). The skill
#   lineage of session 14 trains in CG 3 physics from a standing-pose PD offset, line search 2 since session 21; continue
#   it with all of these options every call (a resumed run's config is --config full plus this call's options, not the
#   checkpoint's: a dropped option reverts to its default):
#   (restore its checkpoint from git history first, see pedestrian_runs.md, session 24)
#   RESUME=1 CKPT_SRC=train/checkpoints/pedestrian_skill_cg TRAIN_ARGS="--hierarchy skill --disc-replay 16 --env init_sampling=clip
#     --set expert_sampling=mixed --env pd_offset=pose --env solver=cg --env solver_iterations=3 --env ls_iterations=2" ... 7
#   then the high level over its export ($OUT/policy.msgpack of a skill call, copied to LOW), in the same physics:
#   TRAIN_ARGS="--hierarchy high --low-level LOW --env pd_offset=pose --env solver=cg --env solver_iterations=3
#     --env ls_iterations=2" EVAL=1 ... 8
#   Baselines: TRAIN_ARGS="--no-amp" (PPO without AMP); no TRAIN_ARGS = plain AMP with direct PD targets.
#   Against discriminator dominance: add "--disc-replay 16" (AMP replay of past policy windows), and (session 25)
#   "--set disc_loss=logistic": BCE and a softplus style reward that is not flat where D is sure (session 28's warm
#   start of 2441 with it followed at twice the error: its reward's larger scale wants a lower --set w_amp).
#   Against the lopsided run above 2 m/s: "--set mirror_weight=0.05" (symmetry loss; trained in session 27).
#   Expert windows drawn per clip instead of per frame (runs as likely as the long walks): "--set expert_sampling=clip";
#   reference-state starts the same way: "--env init_sampling=clip". "mixed" (either option) draws half of each.
#   PD action space centred on a standing pose instead of the joint ranges' middles (new runs; session 10's lineage,
#   train/checkpoints/pedestrian_pose): "--env pd_offset=pose"
#   Warm start from an export (its checkpoint lost; value net and discriminator fresh, policy held 50 iterations):
#   CKPT_SRC=/nonexistent TRAIN_ARGS="--init-policy src/chatdyn/pedestrian/weights/policy.msgpack --disc-replay 16 ..." ...
#   EVAL=1 BENCH=1 ...   # then evaluate the export on the GPU (~1 min) and bench the env (~2 min): budget for them
# A call sends the working tree plus carry, 64 MiB in all: tracked ~18 MiB + one ~10 MiB lineage checkpoint + .whl 23 MiB +
# .pedclips 5.5 MiB. So the tree keeps one lineage's checkpoint (committed with git add -f); the others are in git history
# (restore: git show REV:PATH > PATH, see pedestrian_runs.md) and a call that also carries .whl_pg (12.6 MiB) moves the
# tree's checkpoint aside first.
# Brings back $OUT/ckpt/ckpt_*.msgpack (~10 MB, copy it to its train/checkpoints/ folder), the export
# $OUT/policy.msgpack (~3 MB) and the learning curve $OUT/pedestrian_train_log.jsonl.
set -o pipefail
MIN=${1:-3.4}
source eval/results/device_setup.sh
mkdir -p $OUT/ckpt
CKPT_SRC=${CKPT_SRC:-train/checkpoints/pedestrian}
if [ "${RESUME:-0}" = 1 ]; then cp $CKPT_SRC/ckpt_*.msgpack $OUT/ckpt/ || exit 1; FS=; else FS=--from-scratch; fi
timeout $(python3 -c "print(int($MIN * 60 + 100))") python3 train/train_pedestrian.py --config full --ckpt $OUT/ckpt --keep 1 \
  --minutes $MIN $FS ${TRAIN_ARGS:-} --log $OUT/pedestrian_train_log.jsonl --export $OUT/policy.msgpack > $OUT/train_stdout.log 2>&1
echo "train rc=$?"
grep -v '^{' $OUT/train_stdout.log | tail -8
head -c 600 $OUT/pedestrian_train_log.jsonl; echo; tail -n 1 $OUT/pedestrian_train_log.jsonl
ls -la $OUT $OUT/ckpt
# the device call ends at 600 s: give the eval and bench what is left (session 27's 7-minute call ran out in its eval)
left() { echo $(( ${1} < 585 - SECONDS ? ${1} : 585 - SECONDS )); }
if [ "${EVAL:-0}" = 1 ] && [ "$(left 150)" -lt 90 ]; then echo "eval skipped: $(left 150) s left of the call"; EVAL=0; fi
if [ "${EVAL:-0}" = 1 ]; then
  timeout $(left 150) python3 eval/pedestrian_eval.py --weights $OUT/policy.msgpack --paths 64 --low-paths 32 --plan-paths 64 --seconds 10 \
    --out $OUT/pedestrian > $OUT/eval.log 2>&1; echo "eval rc=$?"; grep '^| ours' $OUT/pedestrian.md
fi
if [ "${BENCH:-0}" = 1 ] && [ "$(left 150)" -lt 90 ]; then echo "bench skipped: $(left 150) s left of the call"; BENCH=0; fi
if [ "${BENCH:-0}" = 1 ]; then
  timeout $(left 150) python3 eval/bench_pedestrian.py --batches 8192 16384 --steps 60 --out $OUT > $OUT/bench.log 2>&1
  echo "bench rc=$?"; tail -6 $OUT/bench.log
fi
