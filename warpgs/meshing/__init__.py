"""The mesh: the map's geometric surfels triangulated into a chunked, edge-manifold mesh that grows with the map,
with seam repair, remeshing, small holes filled and a boundary margin."""
