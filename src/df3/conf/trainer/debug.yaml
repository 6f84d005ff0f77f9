# One train and one val batch through everything, no progress bar: trainer=debug
defaults:
  - cpu
fast_dev_run: true
enable_progress_bar: false
