# @package algo
# TRPO on env=humanoid (picked by conf/config.yaml's algo_env entry; algo.* overrides win).
frames_per_batch: 50000  # modular_rl TRPO battery
envs_per_worker: 64  # more copies share the per-step overhead (benchmarks/RESULTS.md)
