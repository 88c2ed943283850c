"""What every long-running operator shows in the UI: a timer, Blender's progress bar, the status text.

Modal handlers and timers never fire headless (BLENDER_NOTES.md), so operators call these only from
`invoke`/`modal`; their `execute` runs the same work synchronously and prints progress instead.
"""
from __future__ import annotations


def start(op, context, total: int, step_s: float) -> None:
    """Run `op` modally: a timer event every `step_s` seconds, a progress bar from 0 to `total`."""
    wm = context.window_manager
    op._timer = wm.event_timer_add(step_s, window=context.window)
    wm.modal_handler_add(op)
    wm.progress_begin(0, total)


def show(context, done: float, text: str) -> None:
    """Move the progress bar to `done`, put `text` in the status bar and redraw the sidebar."""
    context.window_manager.progress_update(done)
    context.workspace.status_text_set(text)
    for area in context.screen.areas:
        if area.type == "VIEW_3D":
            area.tag_redraw()


def end(op, context) -> None:
    """Stop the timer (once), the progress bar and the status text."""
    wm = context.window_manager
    if getattr(op, "_timer", None) is not None:
        wm.event_timer_remove(op._timer)
        op._timer = None
    wm.progress_end()
    context.workspace.status_text_set(None)
