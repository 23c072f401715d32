# Swimmer-v5 (gymnasium MuJoCo): swim forward in a viscous fluid; 1000-step episodes; 2 actions.
name: swimmer
id: Swimmer-v5
total_frames: 1000000  # default budget
forward_velocity: x_velocity  # step info entry: evaluation logs eval/x_velocity and eval/distance
