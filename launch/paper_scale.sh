#!/usr/bin/env bash
# SInViG at paper scale, from downloaded files to the evolve rounds (docs/PAPER_SCALE.md: each step's
# hardware, memory and time). Run one STEP at a time, on the machines the doc names:
#
#   bash launch/paper_scale.sh convert     # CPU host: public sets -> records + tokenizer corpora
#   bash launch/paper_scale.sh tokenizer   # CPU host
#   bash launch/paper_scale.sh r0          # every training host (jax.distributed; COORDINATOR etc. below)
#   bash launch/paper_scale.sh selfplay    # every host: its shard of SA-1B + OpenImages, streamed
#   bash launch/paper_scale.sh polish      # every host: its shard, through the OpenAI-compatible server LLM
#   bash launch/paper_scale.sh pool        # CPU hosts: the pool as one record file, for the evolve loop
#   bash launch/paper_scale.sh evolve      # every host: R1, R2 (self-play, polish, mix, train, evaluate)
#
#   bash launch/paper_scale.sh --smoke     # (or SMOKE=1) the same steps end to end on tiny real-format
#                                          # files (data_pipelines/samples.py) and a tiny model, on CPU
#   SMOKE_STEPS="convert tokenizer r0" bash launch/paper_scale.sh --smoke   # some of them
#
# Settings (environment): RAW (downloads, laid out as docs/PAPER_SCALE.md says; default data/raw),
# RECORDS (converted records + tokenizer; data/records), WORK (workdirs; workdirs/paper_scale),
# LLM (openai:MODEL@URL), VOCAB (tokenizer size), PROCESS_ID / NUM_PROCESSES (this host's place; 0 / 1),
# GPUS_PER_HOST (self-play processes per host, one per GPU; 1),
# COORDINATOR (host:port of process 0, when the cluster's environment does not say it), OI_CSV / OI_CLASSES /
# OI_IMAGES (the OpenImages files of the pool), SA1B (SA-1B tar shards or directories, comma-separated).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d .venv ] && [ -z "${VIRTUAL_ENV:-}" ] && . .venv/bin/activate

SMOKE=${SMOKE:-0}
if [ "${1:-}" = "--smoke" ]; then SMOKE=1; shift; fi

if [ "$SMOKE" = 1 ]; then
  S=${SMOKE_DIR:-$(mktemp -d -t paper_scale_smoke.XXXXXX)}
  RAW=$S/raw RECORDS=$S/records WORK=$S LLM=identity VOCAB=1104
  OI_CSV=$RAW/openimages/validation-annotations-bbox.csv OI_IMAGES=$RAW/openimages/validation
  INVIG_IMAGES=$RAW/openimages/validation
  STEPS=${SMOKE_STEPS:-samples convert tokenizer r0 selfplay polish pool evolve}
  # configs/sinvig_huge.py's training options (Adam, polynomial decay, scan, remat, bf16, FSDP) at a tiny size
  TRAIN_OVERRIDES=(--config.model.d_model=32 --config.model.num_heads=2 --config.model.enc_layers=2
    --config.model.dec_layers=1 --config.model.ffn_dim=64 --config.model.resnet_width=8
    --config.model.resnet_stages=2 --config.model.resnet_depth=18 --config.model.image_size=16
    --config.model.max_enc_text_len=64 --config.model.max_dec_len=24 --config.model.vocab_size=1152
    --config.data.batch_size=8 --config.data.num_workers=0 --config.train.total_steps=2
    --config.train.log_every=1 --config.train.eval_every=0 --config.train.ckpt_every=2)
  SELFPLAY_OPTS=(--chunk 8 --min_iou -1 --max_batch 16)  # a 2-step model hits nothing: keep every game
  POLISH_OPTS=(--chunk 4 --min_iou -1 --max_games 8)
  # tiny programs: compiling is most of their time, and XLA's backend optimisation is most of compiling
  export XLA_FLAGS="${XLA_FLAGS:-} --xla_backend_optimization_level=0"
  # one persistent compilation cache for the steps: the second shard and the polisher load what the first
  # shard compiled
  export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$S/jax_cache}
  echo "paper-scale smoke run in $S: $STEPS" >&2
else
  RAW=${RAW:-data/raw} RECORDS=${RECORDS:-data/records} WORK=${WORK:-workdirs/paper_scale}
  LLM=${LLM:-openai:Qwen2.5-72B-Instruct@http://127.0.0.1:8000/v1} VOCAB=${VOCAB:-32768}
  OI_CSV=${OI_CSV:-$RAW/openimages/oidv6-train-annotations-bbox.csv} OI_IMAGES=${OI_IMAGES:-$RAW/openimages/train}
  INVIG_IMAGES=${INVIG_IMAGES:-$RAW/openimages/train}
  STEPS=${1:?usage: launch/paper_scale.sh STEP (convert|tokenizer|r0|selfplay|polish|pool|evolve) or --smoke}
  shift
  TRAIN_OVERRIDES=()
  # --no_verify_images: the GPU hosts decode each image once, when it is played (an image that does not
  # decode is then skipped and counted, --skip_invalid), not twice
  SELFPLAY_OPTS=(--chunk 1024 --max_batch 64 --no_verify_images --skip_invalid)
  POLISH_OPTS=(--chunk 512 --llm_batch 512 --max_tokens 256)
fi
# VisDial's records have no target, and the training pipeline takes labeled records only (it stops on a
# mixture source with none): converted, but weighted 0 in training (docs/PAPER_SCALE.md, "Open points")
TRAIN_OVERRIDES+=(--config.data.mixture.visdial_train=0.0)
OI_CLASSES=${OI_CLASSES:-$RAW/openimages/class-descriptions-boxable.csv}
SA1B=${SA1B:-$RAW/sa1b}
PROCESS_ID=${PROCESS_ID:-0} NUM_PROCESSES=${NUM_PROCESSES:-1} GPUS_PER_HOST=${GPUS_PER_HOST:-1}
MULTIHOST=()
if [ "$NUM_PROCESSES" -gt 1 ]; then
  MULTIHOST=(--multihost)
  [ -n "${COORDINATOR:-}" ] && MULTIHOST+=(--coordinator "$COORDINATOR" --num_processes "$NUM_PROCESSES"
                                          --process_id "$PROCESS_ID")
fi
POOL_SPECS=(--pool "sa1b:$SA1B" --pool "openimages:$OI_CSV,$OI_CLASSES:$OI_IMAGES")
SP_OUT=$WORK/r1_selfplay PO_OUT=$WORK/r1_polish

step_samples() {  # smoke only: tiny files in every source's downloaded layout
  python -m data_pipelines.samples --out "$RAW" --images 8 >/dev/null
}

step_convert() {  # the public mixture (docs/DATASETS.md), each train split with its text for the tokenizer
  local c="python -m data_pipelines.convert" q=(-q)
  $c invig --ann "$RAW/invig/invig_train.jsonl" --images "$INVIG_IMAGES" --split train \
    --out "$RECORDS/invig_train.arrayrecord" --corpus "$RECORDS/corpus/invig_train.txt" "${q[@]}"
  for split in val test; do
    $c invig --ann "$RAW/invig/invig_$split.jsonl" --images "$INVIG_IMAGES" --split "$split" \
      --out "$RECORDS/invig_$split.arrayrecord" "${q[@]}"
  done
  $c guesswhat --ann "$RAW/guesswhat/guesswhat.train.jsonl.gz" --images "$RAW/coco" \
    --out "$RECORDS/guesswhat_train.arrayrecord" --corpus "$RECORDS/corpus/guesswhat_train.txt" "${q[@]}"
  $c refcoco --ann "$RAW/refer/refcoco/refs(unc).p" --images "$RAW/coco" --split train \
    --out "$RECORDS/refcoco_train.arrayrecord" --corpus "$RECORDS/corpus/refcoco_train.txt" "${q[@]}"
  $c visdial --ann "$RAW/visdial/visdial_1.0_train.json" --images "$RAW/coco" \
    --out "$RECORDS/visdial_train.arrayrecord" --corpus "$RECORDS/corpus/visdial_train.txt" "${q[@]}"
}

step_tokenizer() {
  python -m sinvig_jax.tokenizer --corpus "$RECORDS"/corpus/*.txt --out "$RECORDS/tokenizer.model" \
    --vocab_size "$VOCAB"
}

step_r0() {  # R0 on the public mixture: configs/sinvig_huge.py, FSDP over every device of every host
  python -m sinvig_jax.train --config configs/sinvig_huge.py --workdir "$WORK/r0" "${MULTIHOST[@]}" \
    --config.data.dir="$RECORDS" --config.tokenizer.path="$RECORDS/tokenizer.model" \
    --config.tokenizer.vocab_size="$VOCAB" "${TRAIN_OVERRIDES[@]}"
}

step_selfplay() {  # R0 plays on SA-1B + OpenImages streamed from the downloaded files; one shard per host
  local sp="python -m sinvig_jax.selfplay --checkpoint $WORK/r0 --out $SP_OUT --round 1 --no_progress"
  if [ "$SMOKE" = 1 ]; then  # two "hosts" one after the other, then the merge (host 0's job)
    for shard in 0 1; do
      $sp "${POOL_SPECS[@]}" "${SELFPLAY_OPTS[@]}" --num_shards 2 --shard "$shard" >/dev/null
    done
    python -m sinvig_jax.selfplay --out "$SP_OUT" --merge >/dev/null
  else  # an agent plays on one device: one process per GPU, shard = host * GPUS_PER_HOST + gpu
    mkdir -p "$WORK"
    local g n=$((NUM_PROCESSES * GPUS_PER_HOST)) pids=()
    for ((g = 0; g < GPUS_PER_HOST; g++)); do
      CUDA_VISIBLE_DEVICES=$g $sp "${POOL_SPECS[@]}" "${SELFPLAY_OPTS[@]}" --num_shards "$n" \
        --shard $((PROCESS_ID * GPUS_PER_HOST + g)) > "$WORK/selfplay_h${PROCESS_ID}g$g.log" 2>&1 &
      pids+=($!)
    done
    for p in "${pids[@]}"; do wait "$p"; done
    # once every host is done, on one of them: python -m sinvig_jax.selfplay --out "$SP_OUT" --merge
  fi
}

step_polish() {  # the kept games through the LLM (four steps) and the Guesser's re-grounding filter
  local n=$NUM_PROCESSES s=$PROCESS_ID
  [ "$SMOKE" = 1 ] && n=1 s=0
  python -m sinvig_jax.polish --data "$SP_OUT/selfplay_r1.arrayrecord" --out "$PO_OUT" --checkpoint "$WORK/r0" \
    --llm "$LLM" --name polished_r1 --num_shards "$n" --shard "$s" --no_progress "${POLISH_OPTS[@]}"
  # with several hosts, once all are done: python -m sinvig_jax.polish --out "$PO_OUT" --merge
}

step_pool() {  # the pool as one record file (what configs/evolve_huge.py's selfplay.split names)
  local c="python -m data_pipelines.convert" n=$NUM_PROCESSES s=$PROCESS_ID
  [ "$SMOKE" = 1 ] && n=2  # two converting processes, as hosts would run them
  for ((i = 0; i < n; i++)); do
    if [ "$SMOKE" = 1 ] || [ "$i" = "$s" ]; then
      $c sa1b --images "$SA1B" --num-shards "$n" --shard "$i" \
        --out "$RECORDS/pool_parts/sa1b-$(printf %03d "$i")of$(printf %03d "$n").arrayrecord" -q
    fi
  done
  if [ "$SMOKE" = 1 ] || [ "$PROCESS_ID" = 0 ]; then
    $c openimages --ann "$OI_CSV" --classes "$OI_CLASSES" --images "$OI_IMAGES" \
      --out "$RECORDS/pool_parts/openimages.arrayrecord" -q
  fi
  if [ "$SMOKE" = 1 ]; then
    $c records --ann "$RECORDS/pool_parts/sa1b-*.arrayrecord,$RECORDS/pool_parts/openimages.arrayrecord" \
      --out "$RECORDS/pool_sa1b_openimages.arrayrecord" -q
  else  # once every host's part is written, on one host:
    echo "then: python -m data_pipelines.convert records --ann '$RECORDS/pool_parts/sa1b-*.arrayrecord," \
         "$RECORDS/pool_parts/openimages.arrayrecord' --out $RECORDS/pool_sa1b_openimages.arrayrecord" >&2
  fi
}

step_evolve() {  # R1 .. R2: configs/evolve_huge.py from R0 (each round: self-play, polish, mix, train, evaluate)
  local cfg=configs/evolve_huge.py extra=()
  if [ "$SMOKE" = 1 ]; then  # its tiny model, on the smoke's records: one round
    cfg=configs/evolve_huge.py:smoke
    extra=(--config.world_size=none --config.rounds=1 --config.train.tokenizer.vocab_size="$VOCAB"
      --config.train.mesh.fsdp=-1
      "--config.train.data.mixture={\"invig_train\": 0.5, \"guesswhat_train\": 0.5, \"refcoco_train\": 0.5}"
      --config.train.data.val=invig_val "--config.dialogue_sources=(\"invig_train\", \"guesswhat_train\")"
      --config.selfplay.split=pool_sa1b_openimages --config.eval.val=invig_val --config.eval.test=invig_test
      --config.eval.crossval=False)
  fi
  [ "$SMOKE" = 1 ] || extra=(--config.train.data.mixture.visdial_train=0.0 --config.train.tokenizer.vocab_size="$VOCAB")
  python -m sinvig_jax.evolve --config "$cfg" --workdir "$WORK/evolve" "${MULTIHOST[@]}" \
    --config.world="$RECORDS" --config.train.tokenizer.path="$RECORDS/tokenizer.model" \
    --config.r0_checkpoint="$WORK/r0" --config.polish.llm="$LLM" "${extra[@]}"
}

for s in $STEPS; do
  t0=$(date +%s)
  "step_$s" "$@"
  echo "step $s: $(( $(date +%s) - t0 )) s" >&2
done
