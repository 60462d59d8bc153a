"""Synthetic bin scenes for density training (paper §III-B): piles of 100–300 parts, randomised.

The simulator renders each scene and its ground truth (`sim_backend.synth_scene`); this package
decides which scenes a folder holds, adds the perception side's density target, writes the files
and runs the scenes in a worker pool. A scene writes:

- `scene_NNNNN_rgb.png`    640×480 colour,
- `scene_NNNNN_depth.png`  uint16 depth in 0.1 mm (0 = invalid),
- `scene_NNNNN.npz`        `dots_uv` (N×2 px, all parts), `weight` (N, how much each counts),
                           `visible` (weight > 0), `visible_px` and `silhouette_px` (N), `in_bin`,
                           `density` (H×W float32 GT, see `scenes.gt_density`),
- `scene_NNNNN.json`       the scene's metadata, written last: a scene whose JSON exists is done,
                           so an interrupted run resumes where it stopped.

`generator.json` (the settings) is written before the first scene and `manifest.json` (all scene
records plus the generator settings) is rewritten at the end (`run.generate`).
"""
