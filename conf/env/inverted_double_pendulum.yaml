# InvertedDoublePendulum-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): balance two poles on a cart; 1000-step episodes; 1 action.
name: inverted_double_pendulum
id: InvertedDoublePendulum-v5
total_frames: 1000000  # default budget
trpo_frames_per_batch: 15000  # TRPO frames per batch (modular_rl TRPO battery)
trpo_envs_per_worker: 64  # TRPO copies per collector worker: more copies share the per-step overhead (benchmarks/RESULTS.md)
