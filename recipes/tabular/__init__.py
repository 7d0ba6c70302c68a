"""Tabular theory check of "Imitation Learning from Imperfection" (NeurIPS 2023).

Exact (dynamic-programming) versions of the paper's objects: episodic MDPs,
data under Assumptions 1 and 3, the closed-form learners BC / NBCU / ISW-BC, the
quantities of Theorem 3 and Example 1. Run everything with
``python -m recipes.tabular.run --out runs/tabular``.
"""
