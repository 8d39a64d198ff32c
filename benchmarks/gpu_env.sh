# Sourced by the GPU scripts of this folder: the output folder ($out, from $1, default
# benchmarks/results), the XLA and JAX settings every GPU result here was measured with
# (a caller's own values win), and the card's name in $out/gpu.txt.
out=${1:-benchmarks/results}
mkdir -p "$out"
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} PYTHONUNBUFFERED=1
export JAX_DEFAULT_MATMUL_PRECISION=${JAX_DEFAULT_MATMUL_PRECISION:-highest}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$out/gpu.txt"
