#!/usr/bin/env bash
# The prepared GPU run (issue 16): the throughput benchmark and the device cases on one GPU.
#
#   pip install -e . 'jax[cuda12]'      # on the GPU machine (or carry the CUDA wheels, docs/parallel.md)
#   bash benchmarks/gpu_benchmarks.sh [OUT_DIR]
#
# Writes OUT_DIR/*.json (default ./gpu_results) and the benchmark sections of docs/benchmarks.md
# (each names its machine).  About 10 minutes on an H100; nothing here needs more than one GPU.
set -euo pipefail
out=${1:-gpu_results}
mkdir -p "$out"
export PYTHONUNBUFFERED=1 JAX_PLATFORMS=cuda
python -c "import jax; d = jax.devices(); print(d); assert d[0].platform == 'gpu', 'no GPU visible'"
cd "$(dirname "$0")/.."
# throughput (spheres and polyhedra, the peers' scene; jaxbreak only: the peers run on CPU)
python benchmarks/bench_throughput.py > "$out/throughput.log"
# replicates on the GPU: impact25 with 40 replicates (one vmapped batch), cold and warm
for run in cold warm; do
  /usr/bin/time -f "%e s wall" python -m jaxbreak impact25 --replicates 40 --json > "$out/impact25_r40_$run.json"
done
# one big bed decomposed on one device against the runner (the decomposition's own cost)
python benchmarks/bench_domains.py --devices 1 --strong 32768 --weak 32768 --steps 1000 --chunk 500 \
  > "$out/domains.log"
echo "results in $out; docs/benchmarks.md updated"
