"""Built-in motion readers, registered through the same hook a third-party plugin uses.

Lazy references: the readers (numpy, h5py for HDF5) are imported when a file is read, not when the plugin
registry is listed. Order matters among readers of one extension: for ``.pkl`` the GRAB dict (``lhand`` /
``rhand``) comes first, then any other dict (DexYCB), then the generic hand-joint array, which reads (or
refuses) whatever is left.
"""

from __future__ import annotations

from dextele import hookimpl


@hookimpl
def dextele_motion_readers():
    """Sign HDF5, MediaPipe landmarks, BVH, GRAB-style MANO pickles, the DexYCB pickle, 21-joint hand arrays."""
    return {"sign": "dextele.motion.readers:SignReader", "mediapipe": "dextele.motion.readers:MediaPipeReader",
            "bvh": "dextele.motion.readers:BvhReader", "grab": "dextele.motion.readers:GrabReader",
            "dexycb": "dextele.motion.readers:DexYCBReader",
            "hand-joints": "dextele.motion.readers:HandJointsReader"}
