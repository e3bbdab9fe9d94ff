"""Figures of a reconstruction: mesh accuracy and completion against the ground truth, image metrics, and the
rendering quality on the training views."""
