# @package algo
# TRPO on env=mountaincar (picked by conf/config.yaml's algo_env entry; algo.* overrides win).
frames_per_batch: 10000  # this project's choice: 10 episodes
