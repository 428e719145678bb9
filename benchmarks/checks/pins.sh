# Sourced by the LiRE-style drivers: one torch thread, and the fp32 code paths pinned to AVX2
# (sb3_pref.precision.ARITHMETIC_PINS), so that a seed gives the same buffer on each of our CPU kinds.
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=${MUJOCO_GL:-osmesa}
export MKL_CBWR=AVX2 ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 NPY_DISABLE_CPU_FEATURES="X86_V4 AVX512_ICL AVX512_SPR"
