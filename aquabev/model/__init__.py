"""AquaBEV networks: encoder -> polar (or Cartesian) query field -> decoder -> BEV logits.

``build_model`` (in ``aquabev.model.aquabev``) builds any registered variant.
"""
