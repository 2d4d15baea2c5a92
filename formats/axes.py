"""The one axis conversion statbody writes: asset frame (+Z up, facing -Y) to the Y-up frame of glTF and BVH."""

import numpy as np

# Rotation of -90 deg about x: asset (x, y, z) -> (x, z, -y). +Z up becomes +Y up and the subject, who
# faces -Y in the asset, faces +Z, the front of a glTF asset by its specification and the usual BVH pose.
Y_UP_FROM_ASSET = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
