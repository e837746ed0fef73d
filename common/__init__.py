"""Shared geometry and formats, below every service and the simulator: the model window, the
dataset shard format, the GeoTIFF reader."""
