"""Drawing: training curves, the speed heatmap, a frame of an episode (matplotlib)."""
