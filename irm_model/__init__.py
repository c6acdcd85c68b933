"""The inverse reachability map: sampling, voxel grid, inversion and slicing, the network, both backends."""
