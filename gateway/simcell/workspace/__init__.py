"""The shared workspace's benchmark: the event simulation, the policies it compares
cellsync with, and the grid of layouts."""
