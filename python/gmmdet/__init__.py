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

`gmmdet.schema.Head` (also `gmmdet.Head`) names a detector head everywhere: publishers, frames,
model files. The arguments that took the older spellings still take them (the wire value 0/1,
the model file's "softmax"/"sigmoid"); what gmmdet returns is a `Head`.

The torch modules are not imported here, so the numpy-only parts work without PyTorch. Nor is
`gmmdet.ipc`, and importing it sets nothing process-wide (`gmmdet.ipc.configure_logging`).

The package lived in ``ipc_schemas/python`` before; it is ``python/`` now, with the same import
paths (``pip install -e python``).
"""

from .model_file import FORMAT_VERSION, load, save_sklearn, score_samples
from .schema import Head

__all__ = ["FORMAT_VERSION", "Head", "load", "save_sklearn", "score_samples"]
