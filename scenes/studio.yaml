source:
  type: synthetic
  scene: studio
