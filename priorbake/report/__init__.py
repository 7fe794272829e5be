"""What a person reads: inspection and validation of a cache, previews, plots."""
