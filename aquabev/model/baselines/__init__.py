"""The seven transferred baselines of Table 1, each a registered ``model.variant``.

Six are projection based (they move image features to the BEV with every frame's K and
T_ref_camera: ``bevformer``, ``surroundocc``, ``voxformer``, ``monoscene``, ``tpvformer``,
``occformer``); ``gaussianformer`` is calibration free. Each module's docstring says what of
the original was kept, changed and dropped (docs/aquabev.md collects them).
"""

from . import bevformer, gaussianformer, monoscene, occformer, surroundocc, tpvformer, voxformer  # noqa: F401

TRANSFERRED = ("surroundocc", "bevformer", "voxformer", "monoscene", "tpvformer", "occformer", "gaussianformer")
