"""Drive the statbody Blender add-on in headless Blender (the ``bpy`` module) and dump what it did.

Run in its own process: ``BLENDER_USER_RESOURCES=DIR python tests/blender_addon_check.py REQUEST.json``
(importing open3d before bpy in one process breaks bpy). The add-on must work with bpy and numpy alone, as
in a real Blender, so this script makes ``scipy`` and the statbody packages unimportable before it starts.
``tests/test_blender_addon.py`` compares the dump with ``BodyAsset``; this script only acts and measures.

REQUEST.json, phase "main"::

    {"phase": "main", "zip": "statbody_blender.zip", "asset": "body.npz", "out": "main.npz",
     "cases": [{"shape": [t], "pose": [[J x 3]], "translation": [3], "shape_first": true}, ...],
     "bad_files": ["broken.npz", ...], "fbx": "body.fbx", "blend": "body.blend",
     "track": "track.npz", "bvh": "motion.bvh", "bvh_shape": [t], "usd": "body.usda"}

phase "reopen": ``{"phase": "reopen", "blend": ..., "shape": [t], "out": ...}`` enables the installed
add-on, opens the saved file and moves the sliders. Positions are in Blender world space (metres).
"""

from __future__ import annotations

import importlib.abc
import json
import sys


class _Block(importlib.abc.MetaPathFinder):
    """Make scipy and the statbody packages unimportable: the add-on must not need them."""

    BLOCKED = ("scipy", "formats", "statbody", "shapemodel", "tracking")

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.BLOCKED:
            raise ImportError(f"{name} is blocked: Blender has no {name}")
        return None


sys.meta_path.insert(0, _Block())

import bpy  # noqa: E402
import numpy as np  # noqa: E402
from blender_check import world_vertices  # noqa: E402  (this folder: bpy and numpy only)

bpy.utils.expose_bundled_modules()  # Blender's own Python modules (its USD ``pxr``), as inside Blender

ADDON = "bl_ext.user_default.statbody_blender"


def heads(arm, names) -> np.ndarray:
    """Posed joint positions (J, 3): the pose bones' heads in world space."""
    bpy.context.evaluated_depsgraph_get()
    m = np.array(arm.matrix_world)
    return np.array([(m @ np.append(np.array(arm.pose.bones[n].head), 1.0))[:3] for n in names])


def rest_heads(arm, names) -> np.ndarray:
    m = np.array(arm.matrix_world)
    return np.array([(m @ np.append(np.array(arm.data.bones[n].head_local), 1.0))[:3] for n in names])


def set_slider_values(body, shape) -> None:
    """What a user does: drag the sliders (shape-key values); then Blender updates the depsgraph."""
    for i, v in enumerate(shape):
        body.data.shape_keys.key_blocks[f"pc{i:02d}"].value = float(v)
    bpy.context.view_layer.update()


def set_pose(arm, names, pose, translation, rest_frame_root) -> None:
    """Pose bones from axis-angle in each bone's rest frame, and the root's translation (world)."""
    for name, aa in zip(names, np.asarray(pose, np.float64)):
        pb = arm.pose.bones[name]
        pb.rotation_mode = "AXIS_ANGLE"
        angle = float(np.linalg.norm(aa))
        axis = aa / angle if angle > 0 else np.array([0.0, 1.0, 0.0])
        pb.rotation_axis_angle = (angle, *axis)
    arm.pose.bones[names[0]].location = np.asarray(rest_frame_root).T @ np.asarray(translation, np.float64)
    bpy.context.view_layer.update()


class Layout:
    """Stands in for a Blender UI layout: records the labels, properties and operators drawn."""

    def __init__(self, root=None):
        self.root = root or self
        if root is None:
            self.text, self.props = [], []

    @staticmethod
    def panel(layout):
        return type("Drawn", (), {"layout": layout})()

    def row(self, **_kw):
        return Layout(self.root)

    column = row

    def label(self, text="", **_kw):
        self.root.text.append(text)

    def prop(self, data, name, text="", **_kw):
        self.root.props.append(f"{text}={getattr(data, name)}")

    def operator(self, idname, text="", **_kw):
        self.root.text.append(f"[{text or idname}]")
        return type("OperatorProperties", (), {})()


def rest_error(rig, body, arm, names) -> float:
    """Largest distance (m) of the rest joints from the regressed joints of the current shape."""
    asset = rig.asset_of(body)
    joints = asset.joints_of(asset.shaped_vertices(rig.current_shape(body)))
    return float(np.abs(rest_heads(arm, names) - joints).max())


def shape_values(body, t) -> np.ndarray:
    return np.array([body.data.shape_keys.key_blocks[f"pc{i:02d}"].value for i in range(t)])


def call(op, **kwargs) -> tuple[str, str]:
    """Run an operator; (result, error text). Blender raises RuntimeError for an operator that reported
    an ERROR: that is the report, not a traceback of the operator."""
    try:
        return ",".join(sorted(op(**kwargs))), ""
    except RuntimeError as exc:
        return "CANCELLED", str(exc)


def main_phase(req: dict, out: dict) -> None:
    result = bpy.ops.extensions.package_install_files(filepath=req["zip"], repo="user_default", enable_on_install=True)
    out["install_result"] = ",".join(sorted(result))
    out["addon_enabled"] = ADDON in bpy.context.preferences.addons
    import importlib

    rig = importlib.import_module(ADDON + ".rig")
    out["blocked_ok"] = "scipy" not in sys.modules and "formats" not in sys.modules

    bpy.ops.wm.read_homefile(use_empty=True)
    res, err = call(bpy.ops.statbody.import_body, filepath=req["asset"])
    out["import_result"], out["import_error"] = res, err
    body = bpy.context.object
    arm = rig.armature_of(body)
    asset = rig.asset_of(body)
    names = [str(n) for n in asset.joint_names]
    t = asset.n_components
    me = body.data
    out["n_vertices"], out["n_faces"] = len(me.vertices), len(me.polygons)
    out["bone_names"] = np.array([b.name for b in arm.data.bones])
    out["bone_parents"] = np.array([b.parent.name if b.parent else "" for b in arm.data.bones])
    keys = me.shape_keys.key_blocks
    out["shape_key_names"] = np.array([k.name for k in keys])
    out["slider_ranges"] = np.array([[k.slider_min, k.slider_max] for k in keys[1:]])
    out["properties"] = np.array(json.dumps({k: v for k, v in body.items() if isinstance(v, (int, float, str))}))
    out["group_names"] = np.array([g.name for g in body.vertex_groups])
    w = np.zeros((len(me.vertices), len(body.vertex_groups)))
    for v in me.vertices:
        for g in v.groups:
            w[v.index, g.group] = g.weight
    out["group_weights"] = w
    out["rest_vertices"] = world_vertices(body)
    out["rest_joints_mean"] = rest_heads(arm, names)

    # 20 random (b, pose): each case changes shape and pose of the previous case's body, in either order
    verts, posed, rest, shapes = [], [], [], []
    for case in req["cases"]:
        if case["shape_first"]:
            set_slider_values(body, case["shape"])
            set_pose(arm, names, case["pose"], case["translation"], asset.rest_frames[0])
        else:
            set_pose(arm, names, case["pose"], case["translation"], asset.rest_frames[0])
            set_slider_values(body, case["shape"])
        shapes.append(shape_values(body, t))
        verts.append(world_vertices(body))
        posed.append(heads(arm, names))
        rest.append(rest_heads(arm, names))
    out["case_shapes"], out["case_vertices"] = np.array(shapes), np.array(verts)
    out["case_joints"], out["case_rest_joints"] = np.array(posed), np.array(rest)
    out["case_status"] = np.array(rig.status.get(body.name, ""))

    # the joints follow whatever mode the user is in: pose mode stays pose mode (and keeps the pose), a
    # hidden armature stays hidden, mesh edit mode defers the update until it is left
    modes = []
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="POSE")
    set_slider_values(body, np.full(t, 1.5))
    modes.append([arm.mode == "POSE" and bpy.context.object == arm, rest_error(rig, body, arm, names)])
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.objects.active = body
    arm.hide_set(True)
    set_slider_values(body, np.full(t, -1.0))
    modes.append([arm.hide_get(), rest_error(rig, body, arm, names)])
    arm.hide_set(False)
    bpy.ops.object.mode_set(mode="EDIT")
    set_slider_values(body, np.full(t, 0.5))
    modes.append([rig.status[body.name].startswith("joints update when"), rest_error(rig, body, arm, names)])
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.update()
    modes.append([bpy.context.mode == "OBJECT", rest_error(rig, body, arm, names)])
    out["mode_checks"] = np.array(modes, dtype=np.float64)
    set_slider_values(body, req["cases"][-1]["shape"])
    out["case_vertices_again"] = world_vertices(body)

    # live measurements of the panel, at the last case's shape
    out["measurements"] = np.array(json.dumps(rig.measurements(body)))

    # the panels and menus draw (headless Blender has no UI: a recording layout stands in for it)
    ui = importlib.import_module(ADDON + ".ui")
    layout = Layout()
    for panel in (ui.STATBODY_PT_shape, ui.STATBODY_PT_measurements, ui.STATBODY_PT_motion):
        assert panel.poll(bpy.context), panel
        panel.draw(Layout.panel(layout), bpy.context)
    ui._menu_import(Layout.panel(layout), bpy.context)
    ui._menu_add(Layout.panel(layout), bpy.context)
    out["panel_text"] = np.array(layout.text)
    out["panel_sliders"] = np.array(layout.props)

    # Random (seeded) and Reset
    call(bpy.ops.statbody.shape_random, seed=3)
    out["random_shape"] = shape_values(body, t)
    out["random_rest_joints"] = rest_heads(arm, names)
    call(bpy.ops.statbody.shape_reset)
    out["reset_shape"] = shape_values(body, t)
    out["reset_rest_joints"] = rest_heads(arm, names)
    set_slider_values(body, req["cases"][-1]["shape"])
    out["final_case_shape"] = shape_values(body, t)

    # cost of a slider change (shape keys + depsgraph update), with and without the joint update
    if req.get("timing"):
        import time

        rng = np.random.default_rng(0)
        shapes = rng.uniform(-3, 3, (int(req["timing"]), t))
        timings = {}
        for label in ("with_joint_update", "without_joint_update"):
            handlers = bpy.app.handlers.depsgraph_update_post
            if label == "without_joint_update":
                handlers.remove(rig.on_depsgraph_update)
            start = time.perf_counter()
            for b in shapes:
                set_slider_values(body, b)
                world_vertices(body)
            timings[label] = (time.perf_counter() - start) / len(shapes)
            if label == "without_joint_update":
                handlers.append(rig.on_depsgraph_update)
        out["timing_s"] = np.array([timings["with_joint_update"], timings["without_joint_update"]])
        set_slider_values(body, req["cases"][-1]["shape"])

    # save (sliders not animated); the reopen phase moves them in a fresh process
    bpy.ops.wm.save_as_mainfile(filepath=req["blend"], copy=True)

    # broken and foreign files
    errors = []
    for path in req["bad_files"]:
        res, err = call(bpy.ops.statbody.import_body, filepath=path)
        errors.append([res, err])
    for path in req.get("bad_motions", []):
        bpy.context.view_layer.objects.active = body
        res, err = call(bpy.ops.statbody.import_motion, filepath=path)
        errors.append([res, err])
    out["bad_file_results"] = np.array(errors)

    # FBX round trip of the posed, shape-changed body (Blender's own exporter and importer)
    for o in bpy.context.view_layer.objects:
        o.select_set(o in (body, arm))
    bpy.context.view_layer.objects.active = body
    out["fbx_export"] = ",".join(bpy.ops.export_scene.fbx(filepath=req["fbx"], use_selection=True, add_leaf_bones=False,
                                                          object_types={"ARMATURE", "MESH"}, bake_anim=False))
    before = set(bpy.data.objects)
    out["fbx_import"] = ",".join(bpy.ops.import_scene.fbx(filepath=req["fbx"]))
    new = [o for o in bpy.data.objects if o not in before]
    fbx_arm = next(o for o in new if o.type == "ARMATURE")
    fbx_body = next(o for o in new if o.type == "MESH")
    out["fbx_bone_names"] = np.array([b.name for b in fbx_arm.data.bones])
    out["fbx_shape_key_names"] = np.array([k.name for k in fbx_body.data.shape_keys.key_blocks])
    out["fbx_shape_values"] = np.array([k.value for k in fbx_body.data.shape_keys.key_blocks[1:]])
    out["fbx_slider_ranges"] = np.array([[k.slider_min, k.slider_max] for k in fbx_body.data.shape_keys.key_blocks[1:]])
    out["fbx_rest_joints"] = rest_heads(fbx_arm, names)
    for k, v in zip(fbx_body.data.shape_keys.key_blocks[1:], out["final_case_shape"]):  # FBX keeps no slider range
        k.slider_min, k.slider_max = -5.0, 5.0
        k.value = float(v)
    out["fbx_vertices"] = world_vertices(fbx_body)
    out["body_vertices_at_export"] = world_vertices(body)
    for o in new:
        bpy.data.objects.remove(o)

    # tracked motion: track.npz with every frame's shape, then motion.bvh on a second body
    bpy.context.view_layer.objects.active = body
    res, err = call(bpy.ops.statbody.import_motion, filepath=req["track"], shape_mode="PER_FRAME", frame_start=0)
    out["track_result"], out["track_error"] = res, err
    scene = bpy.context.scene
    out["scene_fps"] = scene.render.fps / scene.render.fps_base
    out["scene_range"] = np.array([scene.frame_start, scene.frame_end])
    frames_v, frames_j = [], []
    for f in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(f)
        frames_v.append(world_vertices(body).astype(np.float32))
        frames_j.append(heads(arm, names))
    out["track_vertices"], out["track_joints"] = np.array(frames_v), np.array(frames_j)
    out["track_status"] = np.array(rig.status.get(body.name, ""))

    call(bpy.ops.statbody.import_body, use_default=True)
    body2 = bpy.context.object
    arm2 = rig.armature_of(body2)
    set_slider_values(body2, req["bvh_shape"])
    res, err = call(bpy.ops.statbody.import_motion, filepath=req["bvh"], frame_start=0)
    out["bvh_result"], out["bvh_error"] = res, err
    out["bvh_fps"] = scene.render.fps / scene.render.fps_base
    bvh_j = []
    for f in range(scene.frame_start, scene.frame_end + 1):
        scene.frame_set(f)
        bvh_j.append(heads(arm2, names))
    out["bvh_joints"] = np.array(bvh_j)

    # baking the shape into the mesh for export (Apply All Shape Keys): the joints stay where they are
    bpy.context.view_layer.objects.active = body2
    before_v, before_rest = world_vertices(body2), rest_heads(arm2, names)
    bpy.ops.object.shape_key_remove(all=True, apply_mix=True)
    bpy.context.view_layer.update()
    out["baked_changes"] = np.array([np.abs(world_vertices(body2) - before_v).max(), np.abs(rest_heads(arm2, names) - before_rest).max()])

    # a USD asset imports as the same body
    res, err = call(bpy.ops.statbody.import_body, filepath=req["usd"])
    out["usd_result"], out["usd_error"] = res, err
    body3 = bpy.context.object
    out["usd_checksum"] = str(body3["statbody_checksum"])
    out["usd_rest_vertices"] = world_vertices(body3)
    out["usd_shape_key_names"] = np.array([k.name for k in body3.data.shape_keys.key_blocks])
    out["joint_names"] = np.array(names)


def reopen_phase(req: dict, out: dict) -> None:
    bpy.ops.preferences.addon_enable(module=ADDON)
    bpy.ops.wm.open_mainfile(filepath=req["blend"])
    import importlib

    rig = importlib.import_module(ADDON + ".rig")
    body = next(o for o in bpy.data.objects if rig.is_body(o))
    arm = rig.armature_of(body)
    asset = rig.asset_of(body)
    names = [str(n) for n in asset.joint_names]
    out["reopen_slider_ranges"] = np.array([[k.slider_min, k.slider_max] for k in body.data.shape_keys.key_blocks[1:]])
    out["reopen_vertices_before"] = world_vertices(body)
    set_slider_values(body, req["shape"])
    out["reopen_shape"] = shape_values(body, asset.n_components)
    out["reopen_vertices"] = world_vertices(body)
    out["reopen_joints"] = heads(arm, names)
    out["reopen_rest_joints"] = rest_heads(arm, names)
    out["reopen_pose"] = np.array([quaternion_axis_angle(arm.pose.bones[n]) for n in names])
    out["reopen_root_location"] = np.array(arm.pose.bones[names[0]].location)
    out["reopen_measurements"] = np.array(json.dumps(rig.measurements(body)))


def quaternion_axis_angle(pb) -> np.ndarray:
    if pb.rotation_mode == "AXIS_ANGLE":
        angle, *axis = pb.rotation_axis_angle
        return angle * np.asarray(axis)
    q = pb.rotation_quaternion
    return np.array(q.to_axis_angle()[0]) * q.to_axis_angle()[1]


def main(argv: list[str]) -> None:
    with open(argv[0]) as fh:
        req = json.load(fh)
    out: dict = {}
    (main_phase if req["phase"] == "main" else reopen_phase)(req, out)
    np.savez(req["out"], **out)


if __name__ == "__main__":
    main(sys.argv[1:])
