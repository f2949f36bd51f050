"""pam_ilc: error-tracking barrier neuro-adaptive ILC (the paper's controller), its baselines,
the weight store, and the 1 kHz ILC node."""
