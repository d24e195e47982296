"""rollout: trained policies drive the PiPER; the paper's settings and Table II."""
