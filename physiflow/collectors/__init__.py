"""Data collection: motion-chunk datasets for the generators (VLA dataset generation arrives with #6)."""
