"""Factories that build deterministic synthetic inputs (videos, audio, damaged files) for tests."""
