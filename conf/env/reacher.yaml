# Reacher-v5 (gymnasium MuJoCo): move a two-joint arm's tip to a random target; 50-step episodes; 2 actions.
name: reacher
id: Reacher-v5
total_frames: 1000000  # default budget
