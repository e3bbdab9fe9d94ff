# A random room: one of a family of procedural rooms, 2-10 m per side and 2.3-3.5 m high, with 2-8 objects
# (boxes, cylinders, spheres, shelves, statues, pictures) and a lap at 0.8-2 m height looking inwards,
# outwards at the nearer walls, or ahead along the walls. `source.seed` picks the room (any integer >= 0)
# and its texture noise; the camera is the default one (160x120, fx = fy = 130), 90-130 frames.
source:
  type: synthetic
  scene: random
  seed: 0
