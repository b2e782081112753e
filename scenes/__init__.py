"""Scene definitions: the bundled scene TOML files, and the Python builders some of them name.

This package holds definitions only. A builder is a module here with a function
``build(options, ctx) -> dict`` returning ``{"bodies": {...}, "joints": [...], "muscles": {...},
"credits": str}``; a scene names it by module name (``[scene] builder = "myosuite_leg"``) and
:func:`warpmuscle.scene.load_scene` imports it by that name, then the TOML's own tables add to and
override what the builder made. Builders import :mod:`warpmuscle.scene` (for ``BodySpec`` and
``MuscleSpec``); the scene loader never imports this package's code except the builder a scene names.
"""
