"""Meshes to datasets: loading, normalization, exact signed distances and their signs, sampling, splits,
shape ids, the dataset folder layout and ``prepare``. Imports ``sdfrender.utils`` and ``model``."""
