# HalfCheetah-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): run forward; 1000-step episodes; 6 actions.
name: halfcheetah
id: HalfCheetah-v5
total_frames: 1000000  # default budget
trpo_frames_per_batch: 25000  # TRPO frames per batch (between the battery values; not given by the thesis)
trpo_envs_per_worker: 64  # TRPO copies per collector worker: more copies share the per-step overhead (benchmarks/RESULTS.md)
