"""The shared workspace's geometry: tasks and their files, the arms as capsules, segment
distances, swept clearances and the conflict map, coordination, the paper's zone rule, an
approach to a task's start, and its plot."""
