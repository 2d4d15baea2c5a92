"""Import statbody exports into Blender (the ``bpy`` module) and dump what Blender made of them.

Run in its own process (``python tests/blender_check.py REQUEST.json``): it imports only bpy, numpy and
json, because importing open3d before bpy in one process breaks bpy. The test that runs it
(``tests/test_blender_import.py``) compares the dump with ``BodyAsset``; this script only measures.

REQUEST.json::

    {"out": "dump.npz",
     "usd": "body.usda",                       # optional: a write_usd asset
     "poses": [{"elbow_l": [ax, ay, az]}, ...],  # axis-angle per bone, radians, in the bone's rest frame
     "usd_animation": "motion.usda",           # optional: a write_usd_animation file
     "bvh": "motion.bvh",                      # optional: a write_bvh file
     "gltf": "body.glb",                       # optional: a write_gltf file
     "frames": 6}                              # frames of the animation / BVH to sample

Every position is in Blender world space (metres, +Z up).
"""

from __future__ import annotations

import json
import sys

import bpy
import numpy as np


def reset() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def import_usd(path: str) -> None:
    reset()
    result = bpy.ops.wm.usd_import(
        filepath=path, import_skeletons=True, import_blendshapes=True, import_subdivision=False,
        validate_meshes=False, apply_unit_conversion_scale=True, property_import_mode="ALL",
        import_visible_only=False,
    )
    if "FINISHED" not in result:
        raise RuntimeError(f"usd_import of {path} returned {result}")


def objects(kind: str) -> list:
    return [o for o in bpy.data.objects if o.type == kind]


def world_vertices(obj) -> np.ndarray:
    """Evaluated (deformed) vertices of a mesh object, world space (k, 3)."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    depsgraph.update()
    ev = obj.evaluated_get(depsgraph)
    mesh = ev.to_mesh()
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    m = np.array(ev.matrix_world)
    co = co.reshape(-1, 3)
    return co @ m[:3, :3].T + m[:3, 3]


def dump_usd(request: dict, out: dict) -> None:
    import_usd(request["usd"])
    meshes, arms = objects("MESH"), objects("ARMATURE")
    out["usd_n_meshes"], out["usd_n_armatures"] = len(meshes), len(arms)
    obj, arm = meshes[0], arms[0]
    me = obj.data
    out["n_vertices"], out["n_faces"] = len(me.vertices), len(me.polygons)
    loops = np.empty(len(me.loops), dtype=np.int64)
    me.loops.foreach_get("vertex_index", loops)
    sizes = np.empty(len(me.polygons), dtype=np.int64)
    me.polygons.foreach_get("loop_total", sizes)
    out["face_sizes"], out["face_loops"] = sizes, loops
    props = {k: v for holder in (obj, me) for k, v in holder.items() if isinstance(v, (int, float, str))}
    out["mesh_properties"] = np.array(json.dumps(props))
    out["modifiers"] = np.array([m.type for m in obj.modifiers])

    # armature: bones, parents, rest matrices (world)
    bones = arm.data.bones
    aw = np.array(arm.matrix_world)
    out["bone_names"] = np.array([b.name for b in bones])
    out["bone_parents"] = np.array([b.parent.name if b.parent else "" for b in bones])
    out["bone_rest"] = np.array([aw @ np.array(b.matrix_local) for b in bones])

    # vertex groups -> dense weights (k, G)
    groups = [g.name for g in obj.vertex_groups]
    w = np.zeros((len(me.vertices), len(groups)))
    for v in me.vertices:
        for g in v.groups:
            w[v.index, g.group] = g.weight
    out["group_names"], out["group_weights"] = np.array(groups), w

    # shape keys: raw key data, and the evaluated body with each key at 1
    keys = me.shape_keys.key_blocks
    out["shape_key_names"] = np.array([k.name for k in keys])
    out["rest_vertices"] = world_vertices(obj)
    evaluated = []
    for key in keys[1:]:
        key.value = 1.0
        evaluated.append(world_vertices(obj))
        key.value = 0.0
    out["shape_key_vertices"] = np.array(evaluated)

    # posing bones in their rest frames (axis-angle), through the Armature modifier
    posed = []
    for pose in request.get("poses", []):
        for name, aa in pose.items():
            pb = arm.pose.bones[name]
            pb.rotation_mode = "AXIS_ANGLE"
            angle = float(np.linalg.norm(aa))
            axis = np.asarray(aa) / angle if angle > 0 else np.array([0.0, 1.0, 0.0])
            pb.rotation_axis_angle = (angle, *axis)
        posed.append(world_vertices(obj))
        for pb in arm.pose.bones:
            pb.rotation_axis_angle = (0.0, 0.0, 1.0, 0.0)
    out["posed_vertices"] = np.array(posed)


def dump_usd_animation(request: dict, out: dict) -> None:
    import_usd(request["usd_animation"])
    obj, arm = objects("MESH")[0], objects("ARMATURE")[0]
    # Blender gives imported shape keys the slider range [0, 1] and clamps the animated weights to it;
    # sigma weights need a wider range (docs/asset-format.md tells users to do the same)
    for key in obj.data.shape_keys.key_blocks:
        key.slider_min, key.slider_max = -10.0, 10.0
    scene = bpy.context.scene
    verts, heads = [], []
    for f in range(request["frames"]):
        scene.frame_set(f)
        verts.append(world_vertices(obj))
        aw = np.array(arm.matrix_world)
        heads.append([(aw @ np.append(np.array(pb.head), 1.0))[:3] for pb in arm.pose.bones])
    out["anim_vertices"], out["anim_heads"] = np.array(verts), np.array(heads)
    out["anim_bone_names"] = np.array([pb.name for pb in arm.pose.bones])


def dump_bvh(request: dict, out: dict) -> None:
    reset()
    result = bpy.ops.import_anim.bvh(
        filepath=request["bvh"], global_scale=1.0, frame_start=1, use_fps_scale=False,
        update_scene_fps=True, update_scene_duration=True, rotate_mode="NATIVE", axis_forward="-Z", axis_up="Y",
    )
    if "FINISHED" not in result:
        raise RuntimeError(f"import_anim.bvh of {request['bvh']} returned {result}")
    arm = objects("ARMATURE")[0]
    scene = bpy.context.scene
    out["bvh_bone_names"] = np.array([b.name for b in arm.data.bones])
    out["bvh_bone_parents"] = np.array([b.parent.name if b.parent else "" for b in arm.data.bones])
    out["bvh_fps"] = scene.render.fps / scene.render.fps_base
    rest = np.array([np.array(b.matrix_local) for b in arm.data.bones])
    heads, rots = [], []
    for f in range(request["frames"]):
        scene.frame_set(1 + f)  # the importer puts BVH frame 0 on Blender frame 1 (it never keys frame 0)
        aw = np.array(arm.matrix_world)
        pm = np.array([aw @ np.array(pb.matrix) for pb in arm.pose.bones])
        heads.append(pm[:, :3, 3])
        # world rotation of each bone relative to its rest orientation
        rots.append(pm[:, :3, :3] @ np.swapaxes((aw[:3, :3] @ rest[:, :3, :3]), 1, 2))
    out["bvh_heads"], out["bvh_rotations"] = np.array(heads), np.array(rots)


def dump_gltf(request: dict, out: dict) -> None:
    import addon_utils

    reset()
    addon_utils.enable("io_scene_gltf2")
    result = bpy.ops.import_scene.gltf(filepath=request["gltf"])
    if "FINISHED" not in result:
        raise RuntimeError(f"import_scene.gltf of {request['gltf']} returned {result}")
    obj = [o for o in objects("MESH") if o.data.shape_keys][0]  # the importer also adds a bone-shape mesh
    arm = objects("ARMATURE")[0]
    me = obj.data
    out["gltf_n_vertices"], out["gltf_n_faces"] = len(me.vertices), len(me.polygons)
    out["gltf_bone_names"] = np.array([b.name for b in arm.data.bones])
    out["gltf_bone_parents"] = np.array([b.parent.name if b.parent else "" for b in arm.data.bones])
    keys = me.shape_keys.key_blocks
    out["gltf_shape_key_names"] = np.array([k.name for k in keys])
    out["gltf_rest_vertices"] = world_vertices(obj)
    evaluated = []
    for key in keys[1:]:
        key.value = 1.0
        evaluated.append(world_vertices(obj))
        key.value = 0.0
    out["gltf_shape_key_vertices"] = np.array(evaluated)
    groups = [g.name for g in obj.vertex_groups]
    w = np.zeros((len(me.vertices), len(groups)))
    for v in me.vertices:
        for g in v.groups:
            w[v.index, g.group] = g.weight
    out["gltf_group_names"], out["gltf_group_weights"] = np.array(groups), w


def main(argv: list[str]) -> None:
    with open(argv[0]) as fh:
        request = json.load(fh)
    out: dict = {}
    if request.get("usd"):
        dump_usd(request, out)
    if request.get("usd_animation"):
        dump_usd_animation(request, out)
    if request.get("bvh"):
        dump_bvh(request, out)
    if request.get("gltf"):
        dump_gltf(request, out)
    np.savez(request["out"], **out)


if __name__ == "__main__":
    main(sys.argv[1:])
