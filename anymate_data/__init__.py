"""anymate-data: rigged assets in, validated Parquet rigging shards out."""

__version__ = "0.1.0"
