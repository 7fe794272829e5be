"""Cache to files: the layouts other trainers read."""
