"""bpy-free core of Voice2Face: audio, features, template head and rig, models, training."""
