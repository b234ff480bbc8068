"""Motion data: the Motion record, BVH and AMASS import, retargeting, corpus caches, synthesis."""
