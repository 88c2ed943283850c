"""Voice2Face: audio-driven face and tongue rig animation for Blender (paper: Voice2Face, EA SEED).

Only register()/unregister() live here. bpy is imported inside them so that `core/` and
`weights_io/` import without Blender (tests, training, batch tools).
"""


def register() -> None:
    from . import operators, panels
    operators.register()
    panels.register()


def unregister() -> None:
    from . import operators, panels
    panels.unregister()
    operators.unregister()
