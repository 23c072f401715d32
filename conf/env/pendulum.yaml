# Pendulum-v1 (the thesis used Pendulum-v0): swing up and balance; 200-step episodes; one action
# (torque in [-2, 2]).
name: pendulum
id: Pendulum-v1
total_frames: 400000  # default budget: the §4.1 actor-critic ends ≥ −400 on seeds 0–9 at 400k
                      # (at 200k one Beta seed was still on a plateau)
