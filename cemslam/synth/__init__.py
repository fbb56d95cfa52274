"""Synthetic RGB-D sequences in TUM layout with exact ground truth (Open3D tensor raycasting).

The scene is a closed room (x in [-2, 2] m, y in [-1.5, 1.5] m, z in [0, 3] m, world z up) holding
boxes and spheres. Colours come from a *solid* 3D texture evaluated at the ray hit point (world
coordinates for static geometry, object coordinates for moving boxes), so a surface point looks the same
from every view; shading is Lambertian under fixed directional lights (brightness constancy holds up to
8-bit/JPEG quantisation). The texture is low-pass filtered by the pixel footprint (a "mip-map" in 3D) so
fine detail does not alias.

Camera convention: pinhole, x right, y down, z forward; pixel ``(u, v)`` (column, row, integer centres)
looks along ``[(u - cx) / fx, (v - cy) / fy, 1]``. Depth is z-depth (along the optical axis), written as
``uint16 = round(z * 5000)``, 0 where there is no hit or ``z > depth_max_m``.

Output (TUM layout): ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``
(``T_world_cam``), ``calibration.txt`` (``fx fy cx cy``), ``rgb/``, ``depth/``, ``README.txt``; with
``moving_objects > 0`` also ``mask.txt`` + ``mask/`` (8-bit PNG, 0 = static, k = moving object k,
1-based) and ``objects.txt`` (``timestamp object_id tx ty tz qx qy qz qw``, ``T_world_obj``).

Modules: `config` (`SynthConfig`), `scene` (objects, materials, camera trajectory, layout), `texture`
(solid texture), `render` (raycasting and shading) and `writer` (`generate_sequence`, the TUM folder).
Open3D is imported on first use (raycasting, sphere meshes), not by ``import cemslam.synth``.

Example:
    >>> from pathlib import Path
    >>> from cemslam.synth import SynthConfig, generate_sequence
    >>> generate_sequence(Path("samples/synth_room"), SynthConfig(), overwrite=True)  # doctest: +SKIP
"""

from __future__ import annotations

from cemslam.synth.config import DEPTH_SCALE, SynthConfig
from cemslam.synth.scene import ROOM_MAX, ROOM_MIN
from cemslam.synth.writer import generate_sequence

__all__ = ["DEPTH_SCALE", "ROOM_MAX", "ROOM_MIN", "SynthConfig", "generate_sequence"]
