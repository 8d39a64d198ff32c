# Sourced by the GPU scripts of this folder: the output folder ($out, from $1, default
# benchmarks/results), the XLA and JAX settings every GPU result here was measured with
# (a caller's own values win), the flag that also captures XLA's while loops in the CUDA
# graph ($while_graph_flag), and the card's name in $out/gpu.txt.
out=${1:-benchmarks/results}
mkdir -p "$out"
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true} PYTHONUNBUFFERED=1
while_graph_flag="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
export JAX_DEFAULT_MATMUL_PRECISION=${JAX_DEFAULT_MATMUL_PRECISION:-highest}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$out/gpu.txt"
