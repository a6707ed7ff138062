"""LeRobot v3.0 datasets: per-shard writing with lerobot's own writer, aggregation of shard
datasets, the dataset card with lineage, and the completion manifest that marks a published
dataset whole."""
