"""AvatarGo for Blender: plug-and-play self-avatars from consumer VR trackers.

This file is the Blender extension's entry point. It imports nothing from Blender at module level,
so ``python -m avatargo_addon`` and the Blender-free ``core`` work without bpy.
"""


def register() -> None:
    from .blender import registration  # noqa: PLC0415 - keeps bpy out of `import avatargo_addon`

    registration.register()


def unregister() -> None:
    from .blender import registration  # noqa: PLC0415 - keeps bpy out of `import avatargo_addon`

    registration.unregister()
