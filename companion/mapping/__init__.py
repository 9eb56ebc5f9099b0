"""Point cloud, ground segmentation, rolling elevation map, traversability and costmap."""
