"""The run directory: layout, per-asset records, completion markers, atomic writes."""
