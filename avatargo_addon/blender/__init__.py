"""Blender glue: importers, baking, outputs, the extension's UI. Imports bpy."""
