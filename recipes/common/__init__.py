"""What every recipe shares: the quiet progress view of a grid of runs, and its loggers."""
