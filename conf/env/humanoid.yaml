# Humanoid-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): walk forward without falling; 1000-step episodes; 17 actions in [-0.4, 0.4].
name: humanoid
id: Humanoid-v5
total_frames: 1000000  # default budget
trpo_frames_per_batch: 50000  # TRPO frames per batch (modular_rl TRPO battery)
trpo_envs_per_worker: 64  # TRPO copies per collector worker: more copies share the per-step overhead (benchmarks/RESULTS.md)
