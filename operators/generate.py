"""Operator: Generate Lip Sync on a sound strip."""
from __future__ import annotations

import bpy
from bpy.props import StringProperty


class VOICE2FACE_OT_generate_lipsync(bpy.types.Operator):
    """Animate the head's face and tongue from the sound strip's speech"""

    bl_idname = "voice2face.generate_lipsync"
    bl_label = "Generate Lip Sync"
    bl_options = {"REGISTER", "UNDO"}

    strip: StringProperty(name="Strip", default="", description="Sound strip to animate; empty = the active strip")

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "voice2face")

    def execute(self, context):
        from ..core.runtime.audio import (
            AudioError,  # torch-dependent modules load on first use, not at register
        )
        from ..core.runtime.transcript import TranscriptError
        from ..core.runtime.whisper_words import RecognizerError
        from ..weights_io.bundle import BundleError
        from .lipsync import generate_for_strip
        try:
            result = generate_for_strip(context, self.strip)
        except (LookupError, AudioError, BundleError, TranscriptError, RecognizerError) as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        for line in result.details():  # the full list goes to the Info log; the status bar shows the summary
            self.report({"INFO"}, line)
        self.report({"WARNING"} if result.muted else {"INFO"}, result.summary())
        return {"FINISHED"}
