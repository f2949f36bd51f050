"""pam_contract: the topic contract between the PAM nodes (names, types, QoS, conversions) and their declared parameters."""
