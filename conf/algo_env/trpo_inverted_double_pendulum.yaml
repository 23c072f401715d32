# @package algo
# TRPO on env=inverted_double_pendulum (picked by conf/config.yaml's algo_env entry; algo.* overrides win).
frames_per_batch: 15000  # modular_rl TRPO battery
envs_per_worker: 64  # more copies share the per-step overhead (benchmarks/RESULTS.md)
