"""Data: readers for real datasets in their published layouts."""
