"""surgical3d: randomised stereo endoscopic scenes, exact depth, pseudo-labels, Parquet shards."""

__version__ = "0.1.0"
SCHEMA_VERSION = 1
