"""Small meshes and materials the outputs and pictures share."""
from __future__ import annotations

import itertools

import bmesh
import bpy
import numpy as np


def material(name: str, rgba) -> bpy.types.Material:
    m = bpy.data.materials.new(name)
    m.diffuse_color = rgba
    if m.node_tree is None:  # Blender 4.5 (5.0 makes every material a node tree, use_nodes is going)
        m.use_nodes = True
    nt = m.node_tree
    if nt is not None:
        bsdf = next((n for n in nt.nodes if n.type == "BSDF_PRINCIPLED"), None)
        if bsdf is not None:
            bsdf.inputs["Base Color"].default_value = rgba
            bsdf.inputs["Roughness"].default_value = 0.6
    return m


def capsule(ctrl, name: str, mat) -> bpy.types.Object:
    """A mesh of the controller's capsule (eq. 5's shape) in the device frame."""
    bm = bmesh.new()
    a, b, r = np.asarray(ctrl.a), np.asarray(ctrl.b), ctrl.radius
    axis = (b - a) / np.linalg.norm(b - a)
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, ref)
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    rings, seg = 24, 32
    verts = []
    # a capsule as a stack of rings: the bottom hemisphere, the cylinder, the top hemisphere
    for i in range(rings + 1):
        phi = np.pi * i / rings  # 0 .. pi along the whole capsule
        z, rad = -np.cos(phi) * r, np.sin(phi) * r
        centre = a if i <= rings // 2 else b
        if i == rings // 2:
            verts.extend([bm.verts.new(tuple(c + rad * (np.cos(t) * u + np.sin(t) * v)))
                          for t in np.linspace(0, 2 * np.pi, seg, endpoint=False)] for c in (a, b))
            continue
        ring_c = centre + z * axis
        verts.append([bm.verts.new(tuple(ring_c + rad * (np.cos(t) * u + np.sin(t) * v)))
                      for t in np.linspace(0, 2 * np.pi, seg, endpoint=False)])
    for r0, r1 in itertools.pairwise(verts):
        for k in range(seg):
            bm.faces.new((r0[k], r0[(k + 1) % seg], r1[(k + 1) % seg], r1[k]))
    me = bpy.data.meshes.new(name)
    bm.to_mesh(me)
    bm.free()
    for poly in me.polygons:
        poly.use_smooth = True
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    me.materials.append(mat)
    return ob
