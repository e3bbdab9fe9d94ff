"""The map: Gaussian surfels added where a frame shows what the map misses, fitted to the frames of the active
window by rendering and Adam steps, pruned and frozen; with bounded memory for long scans."""
