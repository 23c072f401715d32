# MountainCarContinuous-v0 (thesis §4.1): drive an underpowered car up a hill; 999-step
# episodes, +100 at the goal, -0.1·a² per step; one action (force in [-1, 1]).
name: mountaincar
id: MountainCarContinuous-v0
total_frames: 200000  # default budget
