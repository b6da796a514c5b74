"""What the running service, the lab and the benches share: the configuration, the stream
rules, the estimator bank, the scorer, the service's own message schemas and the recording
hand-over. Nothing here imports service.live, service.lab or service.bench."""
