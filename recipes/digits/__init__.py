"""Noisy-label classification on scikit-learn's bundled digits: BC, NBCU, ISW-BC, oracle."""
