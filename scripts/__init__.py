"""Command-line tools: demo, batch, previews, presets, packaging (run with .venv/bin/python or Blender)."""
