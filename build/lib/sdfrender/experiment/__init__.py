"""Experiments: the folder layout (:mod:`~sdfrender.experiment.layout`), training on a dataset,
reconstruction of a split, a shape's field by id, the shipped default model. Imports ``data``, ``utils``
and ``model``."""
