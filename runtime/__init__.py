"""The runtime every rig process stands on: process loop, clock, control plane, run config, scenario model, watchdog, errors."""
