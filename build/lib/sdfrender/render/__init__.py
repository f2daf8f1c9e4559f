"""Rendering: camera rigs, the Mitsuba/Dr.Jit backend, the sphere tracer and its SDF evaluators, empty
space, Mitsuba renders of GT meshes, image metrics and image files, turntables, the doctor's checks.
Imports ``data``, ``utils`` and ``model``."""
