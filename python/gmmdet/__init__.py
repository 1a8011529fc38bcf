"""Python side of gmmdet.

- `gmmdet.model_file`: fitted scikit-learn ``GaussianMixture`` objects (the GMM-Det authors' way
  of fitting) to gmmdet's model file, and model files back into numpy.
- `gmmdet.ipc`: the iceoryx2 clients of `gmmdet serve` (`DetectorPublisher`, `VerdictSubscriber`).
- `gmmdet.frame`, `gmmdet.export`: one frame of detections in gmmdet's layout; COCO results JSON
  with logits for `gmmdet associate`.
- With PyTorch (``pip install gmmdet[torch]``): `gmmdet.anchor_loss` (CE / focal + Anchor loss),
  `gmmdet.torchvision_loss` (drop-in for torchvision's Faster R-CNN loss), `gmmdet.mmdet_loss`
  (registered with mmdetection when it is importable), `gmmdet.torchvision_logits` (per-detection
  logits out of Faster R-CNN, RetinaNet, FCOS).

The torch modules are not imported here, so the numpy-only parts work without PyTorch.
"""

from .model_file import FORMAT_VERSION, load, save_sklearn, score_samples

__all__ = ["FORMAT_VERSION", "load", "save_sklearn", "score_samples"]
