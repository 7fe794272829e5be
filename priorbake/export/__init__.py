"""Exports of a cached prior into the file layouts other trainers read.

``registry`` maps each format name to its module: ``cmgs`` (CMGS's .pt files),
``nerfstudio`` (nerfstudio and dn-splatter), ``npy`` (every map by name) and
``ply`` (a point cloud to look at); ``common`` holds what they share.
``priorbake.export.registry.export_cache`` runs one.
"""
