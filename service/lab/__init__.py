"""The lab: the study, the tuner and the analysis, offline on the simulated rig; it builds on
service.core and never imports service.live."""
