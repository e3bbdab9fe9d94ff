# A random room (see random.yaml) seen by a Kinect-like depth sensor, with meshing.tau following the noise as
# in room_kinect.yaml.
source:
  type: synthetic
  scene: random
  seed: 0
  depth_noise: true
meshing:
  tau: 0.004
  tau_depth_exponent: 2
