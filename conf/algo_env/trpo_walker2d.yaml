# @package algo
# TRPO on env=walker2d (picked by conf/config.yaml's algo_env entry; algo.* overrides win).
frames_per_batch: 25000  # between the battery values; not given by the thesis
envs_per_worker: 64  # more copies share the per-step overhead (benchmarks/RESULTS.md)
