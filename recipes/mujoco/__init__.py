"""MuJoCo locomotion recipe: the paper's Table 2 and Table 5 (ISW-BC, NBCU, BC, oracle, DemoDICE, DWBC)."""
