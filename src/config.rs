//! Daemon configuration (TOML): rig, plots, schedule, capture, pipeline, mqtt, storage.
