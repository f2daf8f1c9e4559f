"""Evaluation: mesh metrics, ``evaluate`` and its report, ``compare``, visual regression. Imports
``render``, ``experiment``, ``data``, ``utils`` and ``model``."""
