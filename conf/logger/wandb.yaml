# Weights & Biases through TorchRL's WandbLogger. Offline by default: no account, no network;
# the run is stored under <run_dir>/wandb and `wandb sync` uploads it later.
backend: wandb
mode: offline      # offline | online | disabled
project: beta-rl
group: null        # wandb group (e.g. a sweep's name)
tags: []
