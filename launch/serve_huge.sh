#!/usr/bin/env bash
# Serve the paper-scale model (configs/sinvig_huge.py, ~930M parameters, bf16) with RANDOM weights on an
# accelerator: it sizes the service (latency, batch, memory; target < 0.1 s per action) before trained
# weights exist; its answers mean nothing. tests/test_serve.py runs the same path on a tiny config.
# Usage: bash launch/serve_huge.sh [TOKENIZER] [extra `python -m sinvig_jax.serve` flags]
#   then: curl -s 127.0.0.1:8000/readyz   (200 once the bucketed shapes are compiled)
# Load test of the same configuration, in one process:
#   python -m benchmarks.bench_serve --random_config configs/sinvig_huge.py --tokenizer TOKENIZER \
#       --batch_buckets 1,8,64 --text_buckets 64,128,256,512 --clients 1,8,32,64
set -euo pipefail
cd "$(dirname "$0")/.."
TOK=${1:-data/tabletop/tokenizer.model}
shift $(( $# > 0 ? 1 : 0 ))
[ -d .venv ] && . .venv/bin/activate
if [ ! -f "$TOK" ]; then  # the tabletop world's tokenizer, as launch/tabletop_r0.sh makes it
  python -m data_pipelines.tabletop --out data/tabletop --update --workers 2
  python -m sinvig_jax.tokenizer --corpus data/tabletop/corpus.txt --out "$TOK" --vocab_size 1536
fi
# Three batch buckets x four text buckets x three roles: 39 programs to compile at load (cached on disk
# for the next start); more buckets pad less and compile longer. Worker threads share the one copy of
# the weights on the accelerator (worker processes, the CPU backend's default, would each hold one).
exec python -m sinvig_jax.serve --random_config configs/sinvig_huge.py --tokenizer "$TOK" \
  --max_batch 64 --batch_buckets 1,8,64 --text_buckets 64,128,256,512 --max_wait_ms 5 --worker_kind thread "$@"
