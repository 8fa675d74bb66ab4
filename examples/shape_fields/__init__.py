"""shape_fields: a dataset of per-shape neural fields fitted with batchfield."""
