"""sdfrender: prepare, train, reconstruct, render and evaluate neural signed-distance shape models."""

__version__ = "0.1.0"
