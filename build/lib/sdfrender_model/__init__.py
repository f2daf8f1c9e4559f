"""Neural SDF models (DeepSDF and the AttentionSDF family), training, fitting and meshing.

Depends on torch and numpy only; never on sdfrender, drjit or mitsuba.
Consumers use a trained shape through :class:`sdfrender_model.field.ShapeField`.
"""
