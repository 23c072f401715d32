# Humanoid-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): walk forward without falling; 1000-step episodes; 17 actions in [-0.4, 0.4].
name: humanoid
id: Humanoid-v5
total_frames: 1000000  # default budget
forward_velocity: x_velocity  # step info entry: evaluation logs eval/x_velocity and eval/distance
