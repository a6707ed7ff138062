"""Real-to-sim reconstruction stages: ingest (video -> sharp frames), then reconstruction and
alignment. Deliberately imports nothing, so heavy stage modules load only when used."""
