# The observation network's input: the (running-normalized) observation vector, with any image
# entry (the ATV's local map) flattened beside it; the algorithm's tanh MLP (algo.hidden) follows.
name: mlp
