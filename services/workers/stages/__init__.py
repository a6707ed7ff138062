"""Thin stage adapters: download inputs, call the pure stage, upload outputs."""
