"""LiDAR perception: the point cloud as a BEV raster, the learned detector that runs on it, and
what its output maps decode to. The ``lidar`` perception backend (``models.perception.lidar``)
puts them together."""
