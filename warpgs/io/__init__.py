"""What a run reads and writes: USD stages, PLY/OBJ files, checkpoints, the summary picture, the live viewer, and
the run's outputs put together."""
