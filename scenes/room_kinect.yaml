# The default room seen by a Kinect-like depth sensor: axial depth noise of 0.0012 + 0.0019 (z - 0.4)^2 metres
# (6 mm at 2 m, 14 mm at 3 m). The geometric set's depth fidelity (paper eq. 8, meshing.tau) follows the noise
# here: 4 mm (about twice the noise) at 1 m, growing with the square of depth (16 mm at 2 m, 36 mm at 3 m), so
# that nearly every surfel on the surface passes it. The default, the paper's 1 mm, meshes this depth about as
# completely and more accurately (a quarter of the surfels fail it, and their neighbours' fans bridge them):
# docs/RESULTS.md, rows room_kinect and room_noisy.
source:
  type: synthetic
  scene: room
  depth_noise: true
meshing:
  tau: 0.004
  tau_depth_exponent: 2
