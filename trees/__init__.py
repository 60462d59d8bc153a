"""The behaviour tree: the leaves by stage (`trees.behaviours`), the recovery leaves, the
decorators on the cell's clock, the blackboard keys and the builders of the two-stage and
one-stage trees."""
