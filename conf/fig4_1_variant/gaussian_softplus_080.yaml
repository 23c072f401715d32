# @package _global_
# The Gaussian (clipping approach 1), σ by softplus, initial σ = 0.8·h (h: half the action range).
defaults:
  - override /dist: gaussian
dist:
  clip: env
  sigma: softplus
  sigma_init: 0.8
