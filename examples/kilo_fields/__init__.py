"""kilo_fields: a KiloNeRF-style grid of thousands of tiny radiance fields on batchfield.

A teacher radiance field (a built-in analytic scene, or a TorchScript module) is distilled into
one tiny field per occupied cell of a ``G^3`` grid, then fine-tuned on rendered rays whose samples
are routed to their cells by packed evaluation. ``kilo-fields distil`` / ``render`` / ``eval``;
see ``docs/kilo_fields.md``.
"""
