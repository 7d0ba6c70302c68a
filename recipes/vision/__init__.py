"""Image classification with ISW-BC: DomainNet (the paper's Table 4) and noisy-label image data.

Classification is imitation with horizon 1. Frozen backbone features (cached on disk), an
MLP classifier with weighted cross-entropy, and a discriminator on (feature, label) fitted
first and frozen. Commands::

    python -m recipes.vision.benchmark --data-root PATH_OR_EMPTY --out DIR --seeds 0,1,2
    python -m recipes.vision.noisy_labels --image-folder DIR | --hf-dataset NAME --out DIR

Without DomainNet or user data both run on an offline stand-in (scikit-learn digits drawn
in six styles) and say so. See ``recipes/vision/README.md``.
"""
