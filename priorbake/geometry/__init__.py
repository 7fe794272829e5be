"""Pure numpy geometry, one module per topic.

- :mod:`priorbake.geometry.cameras`: centres, poses, neighbours, rays, projection
- :mod:`priorbake.geometry.normals`: normals from depth, orientation
- :mod:`priorbake.geometry.fitting`: scale/shift and Sim(3) fits
- :mod:`priorbake.geometry.confidence`: per-view confidence normalisation
- :mod:`priorbake.geometry.resample`: resizing maps, K with them, bilinear sampling
"""
