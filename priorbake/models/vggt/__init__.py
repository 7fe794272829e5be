"""VGGT: the multi-view model, its pre- and post-processing, and window planning."""
