"""AquaBEV networks: encoder -> polar (or Cartesian) query field -> decoder -> BEV logits.

``build_model`` (in ``aquabev.model.aquabev``) builds any registered variant; importing this
package registers the seven transferred baselines of Table 1 (``aquabev.model.baselines``).
"""

from . import baselines  # noqa: F401  (registers the baseline variants)
