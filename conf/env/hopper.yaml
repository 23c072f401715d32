# Hopper-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): hop forward; 1000-step episodes; 3 actions.
name: hopper
id: Hopper-v5
total_frames: 1000000  # default budget
forward_velocity: x_velocity  # step info entry: evaluation logs eval/x_velocity and eval/distance
