"""Built-in residual terms. Importing this package registers them.

A term is a module with a builder decorated by
:func:`dtamp.register_term`; the builder returns the term's
:class:`dtamp.ResidualFamily` objects for a given transcription context.
"""

from dtamp.terms import (
    boundary,
    collision,
    drawer,
    grasp,
    grasp_orientation,
    limits,
    motion,
    resting,
    weight_rate,
)

__all__ = [
    "boundary",
    "collision",
    "drawer",
    "grasp",
    "grasp_orientation",
    "limits",
    "motion",
    "resting",
    "weight_rate",
]
