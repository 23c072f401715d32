# TorchRL's TensorboardLogger, under <run_dir>/tensorboard.
backend: tensorboard
