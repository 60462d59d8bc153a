"""The runtime layer: config loading, the backend registry and factory, the `Cell`, safety limits,
the gripper model, motions, tick logs and device checks."""
