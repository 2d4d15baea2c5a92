"""Operators, panels and menus of the statbody add-on, and their registration.

(No ``from __future__ import annotations`` here: Blender reads the property annotations of the classes.)
"""

from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from . import rig
from .motion import read_bvh, read_track
from .vendor.formats.io import load_asset
from .vendor.formats.measure import DEFINITIONS
from .vendor.formats.validate import AssetError

DEFAULT_ASSET = Path(__file__).parent / "vendor" / "formats" / "data" / "default_body.npz"


def _fail(op, path, exc: Exception) -> set:
    """Report a problem with an input file as a Blender error (never a traceback)."""
    if isinstance(exc, AssetError):
        op.report({"ERROR"}, str(exc))  # the same text as `statbody validate`
    else:
        op.report({"ERROR"}, f"{path}: cannot import: {type(exc).__name__}: {exc}")
    return {"CANCELLED"}


class STATBODY_OT_import_body(bpy.types.Operator, ImportHelper):
    """Import a statbody body asset (.npz or USD) as a mesh with shape keys and an armature"""

    bl_idname = "statbody.import_body"
    bl_label = "Import statbody Body"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz;*.usd;*.usda;*.usdc", options={"HIDDEN"})
    use_default: BoolProperty(name="Default Body", description="Import the body shipped with statbody", default=False, options={"HIDDEN", "SKIP_SAVE"})

    def invoke(self, context, event):
        if self.use_default:
            return self.execute(context)
        return ImportHelper.invoke(self, context, event)

    def execute(self, context):
        path = DEFAULT_ASSET if self.use_default else Path(self.filepath)
        try:
            asset = load_asset(path)
        except Exception as exc:  # untrusted input: every failure is a report, not a traceback
            return _fail(self, path, exc)
        body = rig.build_body(context, asset, path.name)
        self.report({"INFO"}, f"imported {asset.metadata.get('name')} {asset.asset_version}: {asset.n_vertices} vertices, "
                              f"{asset.n_components} shape keys (-5..+5 sigma), {asset.n_joints} bones -> {body.name}")
        return {"FINISHED"}


class _BodyOperator:
    @classmethod
    def poll(cls, context):
        return rig.body_of(context.object) is not None


class STATBODY_OT_shape_reset(_BodyOperator, bpy.types.Operator):
    """Set every shape parameter to 0 (the mean body) and move the joints with it"""

    bl_idname = "statbody.shape_reset"
    bl_label = "Reset Shape"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        body = rig.body_of(context.object)
        rig.set_shape(context, body, np.zeros(int(body[rig.PROP]["n_components"])))
        return {"FINISHED"}


class STATBODY_OT_shape_random(_BodyOperator, bpy.types.Operator):
    """A random body from the model: every shape parameter drawn from N(0, 1) (clipped to +-3 sigma)"""

    bl_idname = "statbody.shape_random"
    bl_label = "Random Shape"
    bl_options = {"REGISTER", "UNDO"}

    seed: IntProperty(name="Seed", min=0, default=0)
    advance_seed: BoolProperty(default=False, options={"HIDDEN", "SKIP_SAVE"})  # the panel's button: next click, next body

    def execute(self, context):
        body = rig.body_of(context.object)
        t = int(body[rig.PROP]["n_components"])
        rig.set_shape(context, body, np.clip(np.random.default_rng(self.seed).standard_normal(t), -3.0, 3.0))
        if self.advance_seed:
            context.scene.statbody.seed = self.seed + 1
        self.report({"INFO"}, f"random shape, seed {self.seed}")
        return {"FINISHED"}


class STATBODY_OT_import_motion(_BodyOperator, bpy.types.Operator, ImportHelper):
    """Keyframe a tracked motion (statbody track.npz, or a BVH with the rig's joints) on the selected body"""

    bl_idname = "statbody.import_motion"
    bl_label = "Import statbody Motion"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz;*.bvh", options={"HIDDEN"})
    shape_mode: EnumProperty(
        name="Shape",
        items=[
            ("PER_FRAME", "Every Frame", "Key each frame's estimated shape on the shape keys (reproduces track.npz exactly)"),
            ("FINAL", "Final", "Set the last frame's (converged) shape, not animated, so it stays editable"),
            ("KEEP", "Keep Current", "Keep the body's current shape; apply only the motion"),
        ],
        default="PER_FRAME",
    )
    frame_start: IntProperty(name="First Frame", description="Scene frame of the motion's frame 0", default=0)
    set_scene: BoolProperty(name="Set Frame Rate and Range", description="Scene frame rate and range from the file", default=True)
    bvh_scale: FloatProperty(name="BVH Scale", description="Metres per BVH unit (1 for statbody's motion.bvh, 0.01 for centimetres)",
                             default=1.0, min=1e-6)

    def execute(self, context):
        body = rig.body_of(context.object)
        path = Path(self.filepath)
        try:
            asset = rig.asset_of(body)
            if path.suffix.lower() == ".bvh":
                motion = read_bvh(path, asset, rig.current_shape(body), self.bvh_scale)
            else:
                motion = read_track(path, asset)
        except Exception as exc:  # untrusted input: every failure is a report, not a traceback
            return _fail(self, path, exc)
        info = rig.apply_motion(context, body, motion, self.shape_mode, self.frame_start, self.set_scene)
        for note in motion.notes:
            self.report({"WARNING"}, f"{path.name}: {note}")
        self.report({"INFO"}, f"{path.name}: {info['frames']} frames at {info['fps']:g} fps on frames {info['first']}-{info['last']}")
        return {"FINISHED"}


# ----------------------------------------------------------------------------------------- panels
class StatbodySettings(bpy.types.PropertyGroup):
    seed: IntProperty(name="Seed", description="Seed of the next random shape", min=0, default=0)


class _Panel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "statbody"

    @classmethod
    def poll(cls, context):
        return rig.body_of(context.object) is not None


class STATBODY_PT_shape(_Panel, bpy.types.Panel):
    bl_label = "Body Shape"

    def draw(self, context):
        layout = self.layout
        body = rig.body_of(context.object)
        layout.label(text=f"{body.get('statbody_name', body.name)} {body.get('statbody_asset_version', '')}", icon="OUTLINER_OB_ARMATURE")
        row = layout.row(align=True)
        row.operator(STATBODY_OT_shape_reset.bl_idname, text="Reset")
        op = row.operator(STATBODY_OT_shape_random.bl_idname, text="Random")
        op.seed, op.advance_seed = context.scene.statbody.seed, True
        row.prop(context.scene.statbody, "seed", text="Seed")
        col = layout.column(align=True)
        for i, key in enumerate(rig.component_keys(body)):
            ratio = body.get(f"pc{i:02d}_explained_variance_ratio", 0.0)
            if key is None:
                col.label(text=f"pc{i:02d}: shape key missing", icon="ERROR")
            else:
                col.prop(key, "value", text=f"{key.name}  {100 * ratio:.1f}%  (sigma)", slider=True)
        layout.label(text=rig.status.get(body.name, "joints follow the shape"), icon="INFO")


class STATBODY_PT_measurements(_Panel, bpy.types.Panel):
    bl_label = "Measurements"
    bl_parent_id = "STATBODY_PT_shape"

    def draw(self, context):
        body = rig.body_of(context.object)
        try:
            values = rig.measurements(body)
        except Exception as exc:
            self.layout.label(text=f"{type(exc).__name__}: {exc}", icon="ERROR")
            return
        col = self.layout.column(align=True)
        for name, (group, _) in DEFINITIONS.items():
            if name in values and values[name] == values[name]:  # NaN: the section missed the body
                row = col.row()
                row.label(text=name.replace("_", " ").capitalize())
                row.label(text=f"{values[name]:.1f} L" if group == "volume" else f"{1000 * values[name]:.0f} mm")


class STATBODY_PT_motion(_Panel, bpy.types.Panel):
    bl_label = "Motion"

    def draw(self, context):
        layout = self.layout
        layout.operator(STATBODY_OT_import_motion.bl_idname, text="Import track.npz / BVH", icon="ANIM")
        r = context.scene.render
        layout.label(text=f"Scene: {r.fps / r.fps_base:g} fps, frames {context.scene.frame_start}-{context.scene.frame_end}")


def _menu_import(self, context):
    self.layout.operator(STATBODY_OT_import_body.bl_idname, text="statbody Body (.npz, .usd)")
    self.layout.operator(STATBODY_OT_import_motion.bl_idname, text="statbody Motion (track.npz, .bvh)")


def _menu_add(self, context):
    op = self.layout.operator(STATBODY_OT_import_body.bl_idname, text="statbody Body", icon="OUTLINER_OB_ARMATURE")
    op.use_default = True


CLASSES = (
    StatbodySettings, STATBODY_OT_import_body, STATBODY_OT_shape_reset, STATBODY_OT_shape_random,
    STATBODY_OT_import_motion, STATBODY_PT_shape, STATBODY_PT_measurements, STATBODY_PT_motion,
)
HANDLERS = ((bpy.app.handlers.depsgraph_update_post, rig.on_depsgraph_update), (bpy.app.handlers.load_post, rig.on_load))


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.statbody = PointerProperty(type=StatbodySettings)
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)
    bpy.types.VIEW3D_MT_add.append(_menu_add)
    for handlers, fn in HANDLERS:
        if fn not in handlers:
            handlers.append(fn)


def unregister() -> None:
    for handlers, fn in HANDLERS:
        if fn in handlers:
            handlers.remove(fn)
    bpy.types.VIEW3D_MT_add.remove(_menu_add)
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    del bpy.types.Scene.statbody
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
