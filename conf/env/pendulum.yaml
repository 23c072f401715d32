# Pendulum-v1 (the thesis used Pendulum-v0): swing up and balance; 200-step episodes; one action
# (torque in [-2, 2]).
name: pendulum
id: Pendulum-v1
total_frames: 200000  # default budget
