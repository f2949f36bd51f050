"""pam_conformance: the plant side checked against docs/hardware-contract.md."""
