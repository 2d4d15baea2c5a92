"""statbody in Blender: the add-on's source (``addon/``, bpy + numpy, runs inside Blender) and the builder of
its installable extension zip (``package.py``, ``statbody blender-addon``). See docs/blender.md."""
