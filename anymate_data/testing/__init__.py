"""What the package's tests, benchmarks and the demo build instead of real inputs: synthetic shards
written by the real shard writer (`synthetic_shards.make_synthetic_shards`) and a local Objaverse-XL
mirror (`mirror`). Only the recipe runner imports it (for `[fetch] mirror`); fetch and the stages
never do."""
