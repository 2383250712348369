"""AvatarGo's maths: log I/O, humanoid mapping, calibration, the per-frame solve. Never imports bpy."""
