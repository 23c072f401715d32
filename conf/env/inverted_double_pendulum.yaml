# InvertedDoublePendulum-v5 (gymnasium MuJoCo; the thesis used the v1 tasks): balance two poles on a cart; 1000-step episodes; 1 action.
name: inverted_double_pendulum
id: InvertedDoublePendulum-v5
total_frames: 1000000  # default budget
