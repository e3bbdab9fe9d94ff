# The studio seen by a Kinect-like depth sensor: axial depth noise of 0.0012 + 0.0019 (z - 0.4)^2 metres
# (6 mm at 2 m, 14 mm at 3 m), with meshing.tau following the noise as in room_kinect.yaml.
source:
  type: synthetic
  scene: studio
  depth_noise: true
meshing:
  tau: 0.004
  tau_depth_exponent: 2
