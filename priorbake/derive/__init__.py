"""Cache to cache: priors derived from other priors (multi-view consistency confidence)."""
