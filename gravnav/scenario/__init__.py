"""Scenarios: TOML presets resolved into configs, and the deterministic world they build."""
