#!/usr/bin/env bash
# The self-evolution series on the tabletop world and the paper's ablations, by config overrides only.
# Each arm is one `python -m sinvig_jax.evolve` run (R0 -> R2) in its own workdir, resumable; all arms
# start from the same trained R0 (launch/tabletop_r0.sh) except HO, whose R0 is trained on dialogues only;
# steps_only is the control: the rounds' training on the other sources, without self-play data; fit is
# no_polish keeping only games whose answers take one of their questions' alternatives; user_oracle is the
# upper bound where the world's truthful user plays the Oracle in self-play; gentle is no_polish with the
# rounds trained at a fifth of the default rates, gentle_steps_only its control; user_oracle_gentle both;
# needed (and needed_gentle) keeps only the hit games that the Guesser would have missed on the request alone,
# needed_world_oracle also keeps the Oracle's tasks off the self-play data (it learns from the world's data only);
# user_oracle_needed_gentle is the truthful user, that filter and the gentle rates together.
#   bash launch/evolve_ablations.sh [R0_WORKDIR] [ARM ...]
#       arms: main no_polish identity HO steps_only fit user_oracle gentle gentle_steps_only user_oracle_gentle needed needed_gentle
#       user_oracle_needed_gentle needed_world_oracle (default: the first six)
#   SEED=1 bash launch/evolve_ablations.sh workdirs/tabletop_r0 main     another seed of the main series
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d .venv ] && . .venv/bin/activate
R0=${1:-workdirs/tabletop_r0}
shift $(( $# > 0 ? 1 : 0 )) || true
ARMS=("$@")
[ ${#ARMS[@]} -eq 0 ] && ARMS=(main no_polish identity HO steps_only fit)
SEED=${SEED:-0}
GENTLE=(--config.round.overrides='("optim.lr=1e-4", "optim.muon_lr=0.001", "optim.warmup_frac=0.1", "train.eval_every=0", "train.ckpt_every=100")')
CONFIG=configs/evolve_tabletop.py
for arm in "${ARMS[@]}"; do
  case "$arm" in
    main)      extra=(--config.r0_checkpoint="$R0") ;;                                 # polished with the local LLM
    no_polish) extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False) ;;   # raw self-play dialogues
    identity)  extra=(--config.r0_checkpoint="$R0" --config.polish.llm=identity) ;;    # the filter without rewrites
    HO)        extra=(--config.data_mode=HO) ;;                                        # dialogue data only, R0 included
    steps_only) extra=(--config.r0_checkpoint="$R0" --config.round.generated=False) ;;  # the rounds' steps, no data
    fit)       extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.answers_fit=True) ;;
    user_oracle) extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.oracle_user=True) ;;
    gentle)    extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False "${GENTLE[@]}") ;;
    gentle_steps_only) extra=(--config.r0_checkpoint="$R0" --config.round.generated=False "${GENTLE[@]}") ;;
    needed)    extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.dialogue_needed=True) ;;
    needed_world_oracle) extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.dialogue_needed=True --config.round.generated_skip_tasks='("oracle_answer", "oracle_request")') ;;
    needed_gentle) extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.dialogue_needed=True "${GENTLE[@]}") ;;
    user_oracle_needed_gentle) extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.oracle_user=True --config.selfplay.dialogue_needed=True "${GENTLE[@]}") ;;
    user_oracle_gentle) extra=(--config.r0_checkpoint="$R0" --config.polish.enabled=False --config.selfplay.oracle_user=True "${GENTLE[@]}") ;;
    *) echo "unknown arm $arm (main no_polish identity HO steps_only fit user_oracle gentle gentle_steps_only user_oracle_gentle needed needed_gentle user_oracle_needed_gentle needed_world_oracle)" >&2; exit 2 ;;
  esac
  python -m sinvig_jax.evolve --config "$CONFIG" --workdir "workdirs/evolve_${arm}_s${SEED}" \
    --config.seed="$SEED" "${extra[@]}"
done
