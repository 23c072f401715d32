# The off-road ATV driving task (thesis §4.3), built by this project: a batch of vehicles on
# 20 m × 20 m traversability maps, simulated as tensors (beta_rl.envs.OffRoadEnv; one vehicle as
# gymnasium's beta_rl/OffRoad-v0). Actions: steering [-30°, 30°] (rad) and speed [6, 40] km/h (m/s).
# Observations: 6 vehicle-state numbers + a 1 × 20 × 20 local map ahead of the vehicle.
defaults:
  - override /model@_global_.model: conv  # the local map goes through a small CNN (model=mlp flattens it)

name: atv
id: beta_rl/OffRoad-v0
total_frames: 500000          # default budget
kwargs:                       # every constant of the task (beta_rl.envs.offroad.OffRoadSim)
  map: null                   # null: a new procedural map per episode | loop | crossing | forest |
                              # figure_eight (bundled) | a path to a .npy or grey-scale .png
                              # 40 × 40 file (first row north; .png grey 0..255 → [-1, 1])
  map_bank: 1024              # procedural maps drawn from a bank of this many per seed (× 8
                              # rotations/reflections), shared by the envs of a process with that
                              # seed and built as drawn from; 0: generate each one
  max_episode_steps: 100      # commands per episode (20 s at 5 Hz), then a truncation
  substeps: 8                 # integration sub-steps per command (thesis: 0.025 s steps at 5 Hz)
  substep_dt: 0.025           # s per sub-step
  max_steer_deg: 30.0         # steering bound (thesis: ±30°)
  min_speed_kmh: 6.0          # speed-command bounds (thesis: 6 to 40 km/h)
  max_speed_kmh: 40.0
  wheelbase: 2.0              # m, bicycle model: yaw-rate command = v·tan(steer)/wheelbase,
                              # v the measured forward speed (as gym_offroad_nav)
  drift: false                # keep the identified model's slide channel (off, as published)
  process_noise: 0.02         # σ of the multiplicative noise N(1, σ) on the map-frame velocity
                              # (ẋ, ẏ), drawn per sub-step and axis (as gym_offroad_nav)
  low_speed_penalty: 0.02     # k of the per-sub-step penalty k·exp(-decay·speed)
  low_speed_decay: 1.0        # decay, per m/s
  accel_penalty: 0.0005       # c of the per-sub-step penalty c·|Δv|/dt (s), v the map-frame
                              # velocity vector: turning costs too, v·ω (as gym_offroad_nav)
  exit_penalty: 5.0           # paid once when the vehicle leaves the map (a termination)
  start_margin: 3.0           # m: start cells are at least this far from the map's edges
  view_cells: 20              # the local map is view_cells × view_cells pixels of 0.5 m
  terrain:                    # the procedural maps (beta_rl.envs.terrain.TerrainConfig)
    cells: 40                 # 40 × 40 grid ...
    cell_size: 0.5            # ... of 0.5 m cells (thesis: 20 m × 20 m)
    trail_value: 1.0          # traversability of trails (the best)
    rough_low: -0.2           # rough ground: smooth random values in [rough_low, rough_high]
    rough_high: 0.4
    obstacle_value: -1.0      # obstacles, and everything outside the map (the worst)
    obstacles: 10             # round obstacles per map ...
    obstacle_radius: [0.4, 1.0]  # ... of a radius drawn in this range (m)
    trail_width: 1.5          # m of full trail value ...
    trail_edge: 0.5           # ... fading into the ground over this many m
    loop_radius: [5.0, 6.5]   # m, the closed trail loop around the centre
    loop_wobble: 0.6          # m, amplitude of its 2nd and 3rd harmonics
    crossing_trails: 1        # trails from edge to edge, crossing the loop
