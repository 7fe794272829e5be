"""Single-view models described by a declarative TOML spec (Depth-Anything V2, StableNormal, yours)."""
