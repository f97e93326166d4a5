"""sg-tiny: selfgeom's own small multi-view VFM, the default model on a CPU-only machine.

Modules (import them directly; this package imports nothing):

- :mod:`.model`: :class:`~.model.SGTinyConfig` and the network :class:`~.model.SGTiny`;
- :mod:`.adapter`: :class:`~.adapter.SGTinyAdapter` (the :class:`~selfgeom.models.base.VFMAdapter`);
- :mod:`.data`: the synthetic training / held-out data and its seed ranges;
- :mod:`.train`: :class:`~.train.TrainTinyConfig` and :func:`~.train.train_tiny` (``selfgeom train-tiny``).

Shipped weights and model card: ``data/sg_tiny/``.
"""
