"""Points from frames: each frame's depth back-projected into oriented points, and neighbour queries over
point sets."""
