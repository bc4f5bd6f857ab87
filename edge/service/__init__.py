"""The daemon: edge.toml, its loop, records on disk, systemd, process and power telemetry."""
