"""AquaBEV networks: encoder -> polar (or Cartesian) query field -> decoder -> BEV logits.

``aquabev.model.interface`` holds what every variant implements (``BevModel``, ``BevOutput``),
``aquabev.model.registry`` the variants by name and ``build_model``. Importing this package
registers them all: AquaBEV and its ablations (``aquabev.model.aquabev``), the per-cell prior
(``aquabev.model.prior``) and the seven transferred baselines of Table 1
(``aquabev.model.baselines``).
"""

from . import aquabev, baselines, prior  # noqa: F401  (each registers its variants)
