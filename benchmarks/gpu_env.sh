# Sourced by the GPU scripts of this folder: the output folder ($out, from $1, default
# benchmarks/results), the XLA and JAX settings every GPU result here was measured with
# (a caller's own values win), the flag that also captures XLA's while loops in the CUDA
# graph ($while_graph_flag), the card's name in $out/gpu.txt, and `run`, which runs one
# command of a script under its own time limit with its output in $out/log.txt.
out=${1:-benchmarks/results}
mkdir -p "$out"
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} PYTHONUNBUFFERED=1
while_graph_flag="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
export JAX_DEFAULT_MATMUL_PRECISION=${JAX_DEFAULT_MATMUL_PRECISION:-highest}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$out/gpu.txt"
log="$out/log.txt"
# run LIMIT_S XLA_EXTRA COMMAND...: COMMAND with XLA_EXTRA added to XLA_FLAGS, under
# LIMIT_S and, where the script sets `wall` (s), under what is left of it (skipped when
# under 20 s are left), so one slow compilation cannot take the other commands with it.
run() {
  local limit=$1 extra=$2; shift 2
  if [[ -n ${wall:-} ]]; then
    local left=$(( wall - SECONDS ))
    (( left < limit )) && limit=$left
    if (( limit < 20 )); then echo "## skipped, no time left: $*" >> "$log"; return; fi
  fi
  echo "## $* ${extra:+(XLA_FLAGS +$extra) }(limit ${limit} s, at ${SECONDS} s)" >> "$log"
  XLA_FLAGS="$XLA_FLAGS $extra" timeout "$limit" "$@" >> "$log" 2>&1
  echo "## exit $?" >> "$log"
}
