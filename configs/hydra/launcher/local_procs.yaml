# Local processes through joblib, one per core (same as hydra/launcher=joblib with n_jobs=-1).
defaults:
  - joblib

n_jobs: -1
