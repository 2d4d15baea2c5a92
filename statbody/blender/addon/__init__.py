"""statbody body model for Blender: import a statbody body asset as a live, shape-editable character.

- File > Import > statbody Body (.npz, .usd) or Add > statbody Body (the default body): a mesh with one
  shape key per PCA component (slider -5..+5 sigma), an armature with the asset's joints and skin weights,
  and the asset embedded in the .blend (no original file needed later).
- View3D sidebar > statbody: one slider per component, Reset, Random (seeded), live measurements; the
  armature's rest joints follow the shape (the joint regressor), the pose is kept.
- File > Import > statbody Motion: a tracked motion (track.npz, motion.bvh) as keyframes.

Written for statbody (``statbody blender-addon`` writes the installable zip); see docs/blender.md.
bpy and numpy only: the statbody ``formats`` reader is bundled in ``vendor/``.
"""


def register() -> None:
    from . import ui

    ui.register()


def unregister() -> None:
    from . import ui

    ui.unregister()
