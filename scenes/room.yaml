source:
  type: synthetic
  scene: room
