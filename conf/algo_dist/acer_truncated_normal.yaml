# @package dist
# ACER with dist=truncated_normal (picked by conf/config.yaml's algo_dist entry; dist.* overrides win).
sigma: tanh  # σ squashed by tanh into a bounded range: the thesis' ACER setting (§4.2)
