#!/usr/bin/env bash
# The main job on the embedded default: build the tabletop world, train its tokenizer, train round 0
# (R0) of the tiny model on 2 CPU cores, and evaluate it on the InViG-style test split.
# Usage: bash launch/tabletop_r0.sh [DATA_DIR] [WORKDIR] [extra --config.k=v overrides for training]
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-data/tabletop}
WORK=${2:-workdirs/tabletop_r0}
shift $(( $# > 2 ? 2 : $# )) || true
[ -d .venv ] && . .venv/bin/activate

# Writes the splits that are missing or stale (a world from an older default: only those splits change).
python -m data_pipelines.tabletop --out "$DATA" --update --workers 2
if [ ! -f "$DATA/tokenizer.model" ] || [ "$DATA/corpus.txt" -nt "$DATA/tokenizer.model" ]; then
  python -m sinvig_jax.tokenizer --corpus "$DATA/corpus.txt" --out "$DATA/tokenizer.model" --vocab_size 1536
fi
python -m sinvig_jax.train --config configs/tabletop_tiny.py --workdir "$WORK" \
  --config.data.dir="$DATA" --config.tokenizer.path="$DATA/tokenizer.model" "$@"
python -m sinvig_jax.evaluate --checkpoint "$WORK" --data "$DATA" --split test --out "$WORK/results_test.json"
