# A procedural 6 x 4.5 x 3 m studio with more curved objects (pillar, pipe, bolster, drum stool,
# balls), rendered on the fly by Warp ray casting. Defaults: 160x120 pixels, fx = fy = 130,
# 100 frames (one lap looking inwards, then a revisit of the start).
source:
  type: synthetic
  scene: studio
