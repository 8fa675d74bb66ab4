"""vMAP: object-level neural-field SLAM, built on batchfield's public API."""
