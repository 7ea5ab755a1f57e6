"""Occupancy mapping from depth maps with poses, and planning on the maps.

- `occupancy`: OctoMap's log-odds update on a dense bounded voxel grid, pure jittable functions;
- `build`: the grid a sequence needs, the insertion loop, the saved .npz;
- `sequence`: make-data and Redwood sequences with poses and intrinsics;
- `views`: plans (a band of heights collapsed) and their images;
- `octomap_check`: the same scans in an OctoMap OcTree (optional extra `octomap`);
- `score`: maps against a synthetic scene's true occupancy;
- `planning`: A* on a plan, obstacle inflation;
- `navigate`: a simulated robot that maps and replans as frames arrive, and its test scenes.
"""
