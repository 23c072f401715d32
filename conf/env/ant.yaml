# Ant-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): walk forward; 1000-step episodes; 8 actions.
name: ant
id: Ant-v5
total_frames: 1000000  # default budget
forward_velocity: x_velocity  # step info entry: evaluation logs eval/x_velocity and eval/distance
