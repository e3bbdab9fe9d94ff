# The default scene: a procedural 4 x 3 x 2.6 m room rendered on the fly by Warp ray casting.
# Defaults: 160x120 pixels, fx = fy = 130 (about 63 deg horizontal field of view), 90 frames
# (one lap around the room looking inwards, then a revisit of the start), exact depth.
# Try `source.depth_noise: true` for Kinect-like noise (reproducible for `source.seed`),
# `source.max_frames` for a shorter run or more laps, `source.intrinsics` for another camera.
source:
  type: synthetic
  scene: room
