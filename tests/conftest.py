"""Test session settings."""

import torch

# Tiny models: one thread is faster, and far faster when other processes share the cores
# (two threads on a busy 2-core machine ran the same test 15x slower).
torch.set_num_threads(1)
