# TorchRL's CSVLogger, under <run_dir>/csv (metrics.csv is written whatever the logger).
backend: csv
