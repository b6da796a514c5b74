"""derivscope service: Zenoh in, estimators, Zenoh and Rerun out; owns the CLI."""
