"""The running service on Zenoh: intake, worker, the per-rig serving path, the group, the
variants, the status; it builds on service.core and never imports service.lab."""
