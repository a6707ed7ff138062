"""LeRobot v3.0 datasets: the render stage (episodes rendered and written per shard with
lerobot's own writer), the assemble stage (aggregation of shard datasets, the dataset card with
lineage) and the publish stage (file listing and the completion manifest that marks it whole)."""
