"""Driver template for a real PAM rig (docs/hardware-contract.md)."""
