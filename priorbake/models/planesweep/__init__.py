"""Weights-free plane-sweep stereo: the model and its matching cost."""
