"""The body in Blender: mesh, armature, skin weights and shape keys built from a ``BodyAsset``, the embedded
asset that makes the .blend self-contained, rest joints that follow the shape, and motion keyframes.

Data model (all saved in the .blend):

- the **body** is a mesh object with the asset's vertices and faces, one vertex group per joint (the skin
  weights, none dropped), an Armature modifier named ``statbody`` and shape keys ``pc00 ...``: key i at
  value 1 is ``mean + sqrt(lambda_i) e_i`` (+1 sigma), slider range -5..+5, so the key values are the shape
  parameters b in sigma and Blender's shape-key mix is ``v(b)``;
- the **armature** (the body's parent) has one bone per joint, rest matrix ``[O_j | joints(b)_j]`` (the
  asset's rest frame at the regressed joint of the current shape), bones along the local +y;
- the body's custom property group ``statbody`` holds the asset itself (``asset_npz``: the validated,
  checksummed npz, base64) and ``bind_shape``, the shape whose joints the bones rest on; scalar custom
  properties repeat the metadata for people (name, versions, checksum, variance per component).

Rest joints follow the shape (``follow_shape``): after every depsgraph update, a body whose shape-key
values differ from ``bind_shape`` gets its edit bones moved to ``asset.joints_of(asset.shaped_vertices(b))``;
pose bones keep their local rotations and locations, so the pose (axis-angle per joint in its rest frame)
is kept. A body whose shape keys are animated (an imported per-frame motion) keeps its bind shape: the
motion's bone locations carry the per-frame joint offsets instead (``motion.bone_channels``).
"""

from __future__ import annotations

import base64
import contextlib
import tempfile
from pathlib import Path

import bpy
import numpy as np
from bpy.app.handlers import persistent
from mathutils import Matrix

from .motion import Motion, bone_channels, rest_matrices, scene_rate
from .vendor.formats import measure
from .vendor.formats.asset import BodyAsset
from .vendor.formats.npz import read_npz, write_npz
from .vendor.formats.sections import MeshSections

PROP = "statbody"
MODIFIER = "statbody"
SLIDER_RANGE = (-5.0, 5.0)
LINEAR = 1  # FCurve keyframe interpolation enum value of 'LINEAR'

_assets: dict[str, BodyAsset] = {}  # content checksum -> asset decoded from a body
_sections: dict[str, MeshSections] = {}
_measured: dict[str, tuple[bytes, dict]] = {}  # body name -> (shape bytes, measurements)
status: dict[str, str] = {}  # body name -> what the rest joints are doing, for the panel
_busy = False


# ------------------------------------------------------------------------------------ the asset store
def encode_asset(asset: BodyAsset) -> str:
    """The asset as a validated, checksummed npz, base64 text (to store in a custom property)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = write_npz(asset, Path(tmp) / "asset.npz")
        return base64.b64encode(path.read_bytes()).decode("ascii")


def decode_asset(text: str, source: str) -> BodyAsset:
    """The asset stored by ``encode_asset``, read back and fully validated (AssetError otherwise)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{source}.npz"
        path.write_bytes(base64.b64decode(text.encode("ascii"), validate=True))
        return read_npz(path)


def is_body(obj) -> bool:
    return obj is not None and obj.type == "MESH" and PROP in obj and "asset_npz" in obj[PROP]


def armature_of(body):
    mod = body.modifiers.get(MODIFIER)
    return mod.object if mod is not None and mod.type == "ARMATURE" else None


def body_of(obj):
    """The statbody body of ``obj`` (the body itself, or the armature it is deformed by), or None."""
    if is_body(obj):
        return obj
    if obj is not None and obj.type == "ARMATURE":
        return next((o for o in obj.children if is_body(o) and armature_of(o) == obj), None)
    return None


def asset_of(body) -> BodyAsset:
    checksum = str(body[PROP]["checksum"])
    if checksum not in _assets:
        _assets[checksum] = decode_asset(str(body[PROP]["asset_npz"]), f"{body.name} (embedded asset)")
    return _assets[checksum]


def sections_of(body, asset: BodyAsset) -> MeshSections:
    checksum = str(body[PROP]["checksum"])
    if checksum not in _sections:
        _sections[checksum] = MeshSections(asset.faces)
    return _sections[checksum]


def component_keys(body) -> list:
    """The shape keys pc00, pc01, ... in component order (None where a key was deleted)."""
    blocks = body.data.shape_keys.key_blocks if body.data.shape_keys else {}
    return [blocks.get(f"pc{i:02d}") for i in range(int(body[PROP]["n_components"]))]


def current_shape(body) -> np.ndarray:
    """Shape parameters b (t,) in sigma: the component shape-key values."""
    return np.array([k.value if k is not None else 0.0 for k in component_keys(body)], np.float64)


def bind_shape(body) -> np.ndarray:
    return np.array(body[PROP]["bind_shape"], np.float64)


def shape_is_animated(body) -> bool:
    key = body.data.shape_keys
    return key is not None and key.animation_data is not None and key.animation_data.action is not None


def measurements(body) -> dict:
    """Measurements (``formats.measure``, the one definition) of the body's current shape, cached per shape;
    empty when the asset lacks the landmarks they need."""
    b = current_shape(body)
    cached = _measured.get(body.name)
    if cached is not None and cached[0] == b.tobytes():
        return cached[1]
    asset = asset_of(body)
    v = asset.shaped_vertices(b)
    landmarks = dict(zip((str(n) for n in asset.landmark_names), asset.landmarks_of(v)))
    if all(n in landmarks for n in measure.REQUIRED_LANDMARKS):
        values = measure.measurements(v, landmarks, sections_of(body, asset))
    else:
        values = {}
    _measured[body.name] = (b.tobytes(), values)
    return values


# ---------------------------------------------------------------------------------------- building
def build_body(context, asset: BodyAsset, source: str):
    """Create the body (mesh) and its armature in the active collection; returns the body object."""
    global _busy
    name = str(asset.metadata.get("name", "statbody-body"))
    collection = context.collection
    if context.object is not None and context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    _busy = True
    try:
        arm = bpy.data.objects.new(f"{name}-rig", bpy.data.armatures.new(f"{name}-rig"))
        arm.data.display_type = "STICK"
        arm.show_in_front = True
        collection.objects.link(arm)
        me = bpy.data.meshes.new(name)
        me.from_pydata(asset.mean_vertices.astype(np.float64).tolist(), [], asset.faces.tolist())
        me.update()
        if hasattr(me, "shade_smooth"):
            me.shade_smooth()
        body = bpy.data.objects.new(name, me)
        collection.objects.link(body)
        body.parent = arm

        joints = asset.joints_of(asset.mean_vertices.astype(np.float64))
        _create_bones(context, arm, asset, joints)
        _skin(body, asset)
        mod = body.modifiers.new(MODIFIER, "ARMATURE")
        mod.object = arm
        mod.use_vertex_groups, mod.use_bone_envelopes, mod.use_deform_preserve_volume = True, False, False
        _shape_keys(body, asset)
        _store(body, asset, source)
        for o in context.view_layer.objects.selected:
            o.select_set(False)
        body.select_set(True)
        context.view_layer.objects.active = body
    finally:
        _busy = False
    status[body.name] = "joints follow the shape"
    return body


def _create_bones(context, arm, asset: BodyAsset, joints: np.ndarray) -> None:
    names = [str(n) for n in asset.joint_names]
    parents = asset.joint_parents
    y = asset.rest_frames[:, :, 1]
    lengths = np.full(len(names), 0.1)
    w = asset.skin_weight_matrix
    w = w.toarray() if hasattr(w, "toarray") else np.asarray(w)  # dense where scipy is absent (Blender)
    for j in range(len(names)):  # to the first child along +y; leaves: how far their skin reaches
        children = np.flatnonzero(parents == j)
        if children.size:
            lengths[j] = max(float((joints[children[0]] - joints[j]) @ y[j]), 0.02)
        else:
            mine = w[:, j] >= 0.5
            if mine.any():
                lengths[j] = max(float(((asset.mean_vertices[mine] - joints[j]) @ y[j]).max()), 0.02)
    previous = context.view_layer.objects.active
    context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        bones = []
        for j, name in enumerate(names):
            eb = arm.data.edit_bones.new(name)
            eb.head, eb.tail = joints[j], joints[j] + lengths[j] * y[j]
            eb.use_deform = True
            bones.append(eb)
        for j, eb in enumerate(bones):
            if parents[j] >= 0:
                eb.parent = bones[parents[j]]
                eb.use_connect = False
        for eb, m in zip(bones, rest_matrices(asset, joints)):
            eb.matrix = Matrix(m.tolist())
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        context.view_layer.objects.active = previous
    for pb in arm.pose.bones:
        pb.rotation_mode = "QUATERNION"


def _skin(body, asset: BodyAsset) -> None:
    groups = [body.vertex_groups.new(name=str(n)) for n in asset.joint_names]
    idx, w = asset.skin_joint_indices, asset.skin_joint_weights.astype(np.float64)
    for v, slot in zip(*np.nonzero(w > 0)):
        groups[idx[v, slot]].add([int(v)], float(w[v, slot]), "ADD")


def _shape_keys(body, asset: BodyAsset) -> None:
    body.shape_key_add(name="Basis", from_mix=False)
    mean = asset.mean_vertices.astype(np.float64)
    for i, offset in enumerate(asset.shape_basis.reshape(asset.n_components, -1, 3)):
        kb = body.shape_key_add(name=f"pc{i:02d}", from_mix=False)
        kb.data.foreach_set("co", (mean + offset).astype(np.float32).ravel())
        kb.slider_min, kb.slider_max = SLIDER_RANGE
        kb.value = 0.0
    body.data.shape_keys.use_relative = True


def _store(body, asset: BodyAsset, source: str) -> None:
    meta = asset.metadata
    body[PROP] = {
        "asset_npz": encode_asset(asset),
        "checksum": str(meta["checksum"]),
        "n_components": asset.n_components,
        "bind_shape": [0.0] * asset.n_components,
        "source": source,
    }
    body["statbody_name"] = str(meta.get("name", ""))
    body["statbody_asset_version"] = asset.asset_version
    body["statbody_format_version"] = str(meta.get("format_version", ""))
    body["statbody_checksum"] = str(meta["checksum"])
    body["statbody_units"] = str(meta.get("units", "m"))
    body["statbody_total_variance_m2"] = float(asset.total_variance)
    for i in range(asset.n_components):
        body[f"pc{i:02d}_eigenvalue_m2"] = float(asset.variances[i])
        body[f"pc{i:02d}_explained_variance_ratio"] = float(asset.explained_variance_ratio[i])


# ------------------------------------------------------------------------- rest joints follow the shape
@contextlib.contextmanager
def _edit_bones(context, arm):
    """Armature edit mode on ``arm`` for the block, restoring the mode, active object and visibility."""
    view_layer = context.view_layer
    previous, mode = view_layer.objects.active, arm.mode
    hidden, disabled = arm.hide_get(view_layer=view_layer), arm.hide_viewport
    arm.hide_set(False, view_layer=view_layer)
    arm.hide_viewport = False
    view_layer.objects.active = arm
    try:
        bpy.ops.object.mode_set(mode="EDIT")
        yield arm.data.edit_bones
    finally:
        bpy.ops.object.mode_set(mode=mode if mode in ("OBJECT", "POSE") else "OBJECT")
        view_layer.objects.active = previous
        arm.hide_viewport = disabled
        arm.hide_set(hidden, view_layer=view_layer)


def set_rest(context, body, shape: np.ndarray) -> None:
    """Move the armature's rest joints (edit bones) to the regressed joints of ``shape`` (t,) sigma."""
    global _busy
    asset, arm = asset_of(body), armature_of(body)
    joints = asset.joints_of(asset.shaped_vertices(np.asarray(shape, np.float64)))
    body[PROP]["bind_shape"] = [float(x) for x in shape]
    names = [str(n) for n in asset.joint_names]
    _busy = True
    try:
        with _edit_bones(context, arm) as edit_bones:
            for name, m in zip(names, rest_matrices(asset, joints)):
                edit_bones[name].matrix = Matrix(m.tolist())
    finally:
        _busy = False


def follow_shape(context, body) -> str:
    """Bring the rest joints to the body's current shape when it changed; returns the status text."""
    arm = armature_of(body)
    if arm is None:
        text = "no armature (the statbody Armature modifier has no object)"
    elif shape_is_animated(body):
        text = "shape is animated: joints stay at the motion's bind shape"
    elif None in component_keys(body):
        text = "component shape keys removed or renamed: joints stay where they are"
    else:
        b = current_shape(body)
        if np.array_equal(b, bind_shape(body)):
            text = "joints follow the shape"
        elif context.mode not in ("OBJECT", "POSE") or arm.name not in context.view_layer.objects:
            text = "joints update when you are back in Object or Pose mode" if arm.name in context.view_layer.objects \
                else "joints cannot update: the armature is not in this view layer"
        else:
            set_rest(context, body, b)
            text = "joints follow the shape"
    status[body.name] = text
    return text


def set_shape(context, body, shape: np.ndarray) -> None:
    """Set the component shape keys to ``shape`` (t,) sigma (clipped to the slider range) and move the joints."""
    for k, v in zip(component_keys(body), np.asarray(shape, np.float64)):
        if k is not None:
            k.value = float(np.clip(v, k.slider_min, k.slider_max))
    follow_shape(context, body)


def scene_bodies(scene) -> list:
    return [o for o in scene.objects if is_body(o)]


@persistent
def on_depsgraph_update(scene, depsgraph) -> None:
    if _busy or bpy.app.is_job_running("RENDER"):
        return
    context = bpy.context
    if getattr(context, "view_layer", None) is None:
        return
    for body in scene_bodies(scene):
        try:
            follow_shape(context, body)
        except Exception as exc:  # never break Blender's update loop; the panel shows what happened
            status[body.name] = f"joints not updated: {type(exc).__name__}: {exc}"


@persistent
def on_load(*_args) -> None:
    _assets.clear()
    _sections.clear()
    _measured.clear()
    status.clear()


# -------------------------------------------------------------------------------------------- motion
def _fcurves(id_data, action_name: str):
    """A new action on ``id_data`` and its F-curve collection (layered actions with slots in Blender 4.4+,
    ``action.fcurves`` before)."""
    ad = id_data.animation_data or id_data.animation_data_create()
    action = bpy.data.actions.new(action_name)
    ad.action = action
    if hasattr(action, "slots"):
        slot = ad.action_slot
        if slot is None:
            slot = action.slots.new(id_type=id_data.id_type, name=id_data.name)
            ad.action_slot = slot
        from bpy_extras.anim_utils import action_ensure_channelbag_for_slot

        return action_ensure_channelbag_for_slot(action, slot).fcurves
    return action.fcurves


def _key(fcurves, data_path: str, index: int, frames: np.ndarray, values: np.ndarray) -> None:
    """One F-curve with a linear key on every frame (frames (F,), values (F,))."""
    fc = fcurves.new(data_path, index=index)
    kp = fc.keyframe_points
    kp.add(len(frames))
    kp.foreach_set("co", np.column_stack([frames, values]).astype(np.float32).ravel())
    kp.foreach_set("interpolation", np.full(len(frames), LINEAR, np.int32))
    fc.update()


def apply_motion(context, body, motion: Motion, shape_mode: str = "PER_FRAME", frame_start: int = 0, set_scene: bool = True) -> dict:
    """Keyframe ``motion`` on the body: every bone's rotation (and location: the root's translation, plus the
    joint offsets of per-frame shapes) and, with ``shape_mode`` 'PER_FRAME', every frame's shape on the
    shape keys; 'FINAL' sets the last frame's shape (not animated, so it stays editable), 'KEEP' keeps
    the body's current shape. Frame f of the motion goes on scene frame ``frame_start + f``; with
    ``set_scene`` the scene's frame rate and range become the motion's. Returns a summary."""
    asset, arm = asset_of(body), armature_of(body)
    F, t = motion.frames, asset.n_components
    key = body.data.shape_keys
    if shape_mode == "PER_FRAME" and motion.shape is not None:
        shapes = motion.shape
    else:
        if key.animation_data is not None:
            key.animation_data_clear()
        fixed = motion.shape[-1] if shape_mode == "FINAL" and motion.shape is not None else current_shape(body)
        shapes = np.broadcast_to(fixed, (F, t))
    bind = np.array(shapes[-1], np.float64)
    keys = component_keys(body)
    for k, v in zip(keys, bind):
        if k is not None:
            k.value = float(v)
    set_rest(context, body, bind)
    quaternions, locations = bone_channels(asset, motion, shapes, bind)
    frames = frame_start + np.arange(F, dtype=np.float64)
    name = Path(motion.source).stem
    fcurves = _fcurves(arm, f"{body.name} {name}")
    for j, bone in enumerate(str(n) for n in asset.joint_names):
        pb = arm.pose.bones[bone]
        pb.rotation_mode = "QUATERNION"
        for i in range(4):
            _key(fcurves, f'pose.bones["{bone}"].rotation_quaternion', i, frames, quaternions[:, j, i])
        for i in range(3):
            _key(fcurves, f'pose.bones["{bone}"].location', i, frames, locations[:, j, i])
    if shape_mode == "PER_FRAME" and motion.shape is not None:
        if key.animation_data is not None:
            key.animation_data_clear()
        key_curves = _fcurves(key, f"{body.name} {name} shape")
        for i, k in enumerate(keys):
            if k is not None:
                _key(key_curves, f'key_blocks["{k.name}"].value', 0, frames, shapes[:, i])
    scene = context.scene
    if set_scene:
        scene.render.fps, scene.render.fps_base = scene_rate(motion.fps)
        scene.frame_start, scene.frame_end = frame_start, frame_start + F - 1
    scene.frame_set(frame_start)
    follow_shape(context, body)
    return {"frames": F, "fps": motion.fps, "first": frame_start, "last": frame_start + F - 1}
