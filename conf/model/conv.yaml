# A small CNN for an image entry of the observation (the ATV's 1 × 20 × 20 local map), in the
# spirit of the maze-navigation networks of Mnih et al. 2016 that the thesis cites (§4.3): two
# ReLU convolutions and a ReLU linear layer, concatenated with the running-normalized observation
# vector and followed by the algorithm's tanh MLP (algo.hidden). Each network (policy, value,
# advantage) has its own CNN.
name: conv
channels: [16, 32]   # output channels of the two convolutions
kernels: [4, 3]      # their kernel sizes
strides: [2, 2]      # their strides (20 × 20 → 9 × 9 → 4 × 4)
features: 128        # the linear layer's width
