"""Add-on preferences: whether the Python dependencies import, and a button to install them."""
from __future__ import annotations

import bpy

from ..operators.dependencies import PACKAGES, missing_packages


class Voice2FacePreferences(bpy.types.AddonPreferences):
    bl_idname = __package__.rpartition(".")[0]

    def draw(self, context):
        layout = self.layout
        missing = set(missing_packages())
        for name in PACKAGES:
            ok = name not in missing
            layout.label(text=f"{name}: {'available' if ok else 'missing'}", icon="CHECKMARK" if ok else "ERROR")
        if missing:
            layout.operator("voice2face.install_dependencies")
