"""py_trees behaviours (leaves) and the tree builders (two-stage, one-stage)."""
