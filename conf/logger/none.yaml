# No logger beyond the run's own metrics.csv.
backend: none
