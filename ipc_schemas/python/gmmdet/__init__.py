"""Python side of gmmdet.

`gmmdet.model_file` writes fitted scikit-learn ``GaussianMixture`` objects (the GMM-Det authors'
way of fitting) to gmmdet's model file, and reads model files back into numpy.
"""

from .model_file import FORMAT_VERSION, load, save_sklearn, score_samples

__all__ = ["FORMAT_VERSION", "load", "save_sklearn", "score_samples"]
