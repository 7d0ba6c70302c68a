"""Atari recipe: ISW-BC and baselines on pixels, data in the DQN Replay Dataset format."""
