"""Dense mapping: incremental TSDF fusion and marching cubes, offline and beside the tracker."""
