# Two local jobs at a time (joblib), each with one torch thread (num_threads: 1 in train.yaml).
defaults:
  - joblib

n_jobs: 2
