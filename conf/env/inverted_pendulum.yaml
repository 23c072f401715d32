# InvertedPendulum-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): balance a pole on a cart; 1000-step episodes; 1 action.
name: inverted_pendulum
id: InvertedPendulum-v5
total_frames: 1000000  # default budget
